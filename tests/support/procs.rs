//! What /proc says of a process, shared by the tests and the benchmarks.

/// The fields of `/proc/PID/stat` after "pid (comm)": state, ppid, ... (none if it is gone).
fn stat_fields(pid: i32) -> Option<Vec<String>> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let rest = stat.rsplit(')').next().unwrap_or("");
    Some(rest.split_whitespace().map(str::to_string).collect())
}

/// Whether a process exists (and is not a zombie).
pub fn alive(pid: i32) -> bool {
    stat_fields(pid).is_some_and(|f| f.first().is_some_and(|state| state != "Z"))
}

/// utime + stime of a process, clock ticks; 0 once it is gone.
pub fn cpu_ticks(pid: i32) -> u64 {
    let Some(fields) = stat_fields(pid) else {
        return 0;
    };
    // utime is the 12th field after "pid (comm)", stime the 13th.
    let field = |i: usize| {
        fields
            .get(i)
            .and_then(|v| v.parse::<u64>().ok())
            .unwrap_or(0)
    };
    field(11) + field(12)
}

/// Pids of the processes whose parent is `pid`.
pub fn children_of(pid: i32) -> Vec<i32> {
    let Ok(entries) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    entries
        .flatten()
        .filter_map(|entry| entry.file_name().to_string_lossy().parse::<i32>().ok())
        .filter(|&child| {
            stat_fields(child).and_then(|f| f.get(1).and_then(|p| p.parse::<i32>().ok()))
                == Some(pid)
        })
        .collect()
}
