//! Slides whose residual stands out from the other slides'. A misread caliper (0.2057 m
//! read as 0.2507 m) passes the rejection bound, which is generous on purpose, but leaves
//! that one slide far off a fit the others agree on. The yardstick is robust, so that the
//! outlier cannot widen it: the median and the median absolute deviation (MAD) of the
//! slides' normalised residuals, and Iglewicz and Hoaglin's modified z-score
//! `0.6745·(x − median) / MAD`.

/// Fewest slides for a verdict: with fewer, median and MAD say little about any one of them.
pub const MIN_SLIDES: usize = 5;

/// The modified z-score above which a slide is an outlier (Iglewicz and Hoaglin's 3.5).
pub const THRESHOLD: f64 = 3.5;

/// The normal quantile at 0.75: makes a MAD comparable with a standard deviation.
const MAD_TO_SIGMA: f64 = 0.6745;

/// The least MAD, in units of a slide's own noise: slides that all fit within their noise
/// agree, however closely they agree with each other.
const MAD_FLOOR: f64 = 0.5;

/// A value that stands out, by its index among the values.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Outlier {
    pub index: usize,
    /// Its modified z-score, above [`THRESHOLD`].
    pub score: f64,
}

/// The values above the others, as modified z-scores against their median and MAD. Only
/// large values count: a slide that fits better than the rest is no mistake. Each value is
/// a residual over its noise (dimensionless, ≥ 0); non-finite values are outliers.
pub fn outliers(values: &[f64]) -> Vec<Outlier> {
    if values.len() < MIN_SLIDES {
        return Vec::new();
    }
    let finite: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    let center = median(&finite);
    let deviations: Vec<f64> = finite.iter().map(|v| (v - center).abs()).collect();
    let mad = median(&deviations).max(MAD_FLOOR);
    values
        .iter()
        .enumerate()
        .filter_map(|(index, v)| {
            let score = match v.is_finite() {
                true => MAD_TO_SIGMA * (v - center) / mad,
                false => f64::INFINITY,
            };
            (score > THRESHOLD).then_some(Outlier { index, score })
        })
        .collect()
}

/// The median; 0 for none.
fn median(values: &[f64]) -> f64 {
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    match sorted.len() {
        0 => 0.0,
        n if n % 2 == 1 => sorted[n / 2],
        n => 0.5 * (sorted[n / 2 - 1] + sorted[n / 2]),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_value_far_above_the_others_is_the_outlier() {
        let values = [1.1, 0.9, 1.3, 0.7, 1.0, 40.0, 1.2, 0.8];
        let found = outliers(&values);
        assert_eq!(found.len(), 1, "{found:?}");
        assert_eq!(found[0].index, 5);
        // Median 1.05; the MAD, 0.2, is below its floor: 0.6745 · 38.95 / 0.5.
        assert!((found[0].score - 52.544).abs() < 0.001, "{found:?}");
    }

    #[test]
    fn a_spread_that_is_all_noise_flags_nothing() {
        // Residuals of a few sigma, as noise gives them: none stands out.
        assert!(outliers(&[0.3, 2.1, 1.4, 0.8, 2.9, 1.7, 0.5]).is_empty());
        // All alike: the floor keeps a tiny MAD from making a slight excess an outlier.
        assert!(outliers(&[1.0, 1.0, 1.0, 1.0, 1.0, 2.5]).is_empty());
        assert_eq!(outliers(&[1.0, 1.0, 1.0, 1.0, 1.0, 4.0])[0].index, 5);
    }

    #[test]
    fn small_values_and_few_slides_are_no_outliers() {
        // A slide that fits far better than the rest is not suspicious.
        assert!(outliers(&[30.0, 31.0, 29.0, 30.5, 0.1]).is_empty());
        // Four slides are too few for a verdict, however far off one is.
        assert!(outliers(&[1.0, 1.1, 0.9, 100.0]).is_empty());
        assert!(outliers(&[]).is_empty());
    }

    #[test]
    fn a_value_that_is_not_a_number_is_an_outlier() {
        let found = outliers(&[1.0, 1.2, f64::NAN, 0.9, 1.1]);
        assert_eq!(found.len(), 1);
        assert_eq!(found[0].index, 2);
        assert!(found[0].score.is_infinite());
    }
}
