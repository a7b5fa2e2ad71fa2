"""Reference implementation of calflow's paper network for the `nn` benchmark.

scikit-learn's MLPRegressor with the paper's network: hidden layers (50, 50), tanh, plain
SGD with classical momentum 0.65, constant learning rate, no weight decay, standardised
inputs and outputs, up to `--epochs` passes, stopping as scikit-learn does by default (the
training loss has not improved by 1e-4 for 10 passes) unless `--every-epoch`.

    python3 nn_reference.py TRAIN.csv --verify VERIFY.csv --epochs 300 --learning-rate 0.01

Prints one JSON line: training seconds (wall and CPU), passes run, inference samples per second (one call
over all rows), the training MSE per axis and, with `--verify`, the verification MSE and the
correlation coefficient of output and reference per axis.
"""

import argparse
import json
import time
import warnings

import numpy as np
import sklearn
from sklearn.exceptions import ConvergenceWarning
from sklearn.neural_network import MLPRegressor

READING = ["ax", "ay", "az"]
REFERENCE = ["ref_ax", "ref_ay", "ref_az"]


def load(path):
    """The readings and references of a table CSV, found by their column names."""
    with open(path) as f:
        header = f.readline().strip().split(",")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    columns = lambda names: data[:, [header.index(n) for n in names]]
    return columns(READING), columns(REFERENCE)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("table")
    parser.add_argument("--verify")
    parser.add_argument("--epochs", type=int, default=300)
    parser.add_argument("--learning-rate", type=float, default=0.01)
    parser.add_argument("--batch-size", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--every-epoch", action="store_true")
    args = parser.parse_args()

    readings, reference = load(args.table)
    x_mean, x_std = readings.mean(axis=0), readings.std(axis=0)
    y_mean, y_std = reference.mean(axis=0), reference.std(axis=0)
    x = (readings - x_mean) / x_std
    y = (reference - y_mean) / y_std

    stopping = (
        {"n_iter_no_change": args.epochs + 1, "tol": 0.0} if args.every_epoch else {}
    )
    network = MLPRegressor(
        hidden_layer_sizes=(50, 50),
        activation="tanh",
        solver="sgd",
        learning_rate="constant",
        learning_rate_init=args.learning_rate,
        momentum=0.65,
        nesterovs_momentum=False,
        alpha=0.0,
        batch_size=args.batch_size,
        max_iter=args.epochs,
        shuffle=True,
        random_state=args.seed,
        **stopping,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        start, start_cpu = time.perf_counter(), time.process_time()
        network.fit(x, y)
        train_seconds = time.perf_counter() - start
        train_cpu_seconds = time.process_time() - start_cpu

    start = time.perf_counter()
    predicted = network.predict(x) * y_std + y_mean
    infer_seconds = time.perf_counter() - start
    result = {
        "sklearn_version": sklearn.__version__,
        "train_seconds": train_seconds,
        "train_cpu_seconds": train_cpu_seconds,
        "epochs": network.n_iter_,
        "infer_samples_per_second": len(x) / infer_seconds,
        "train_mse": ((predicted - reference) ** 2).mean(axis=0).tolist(),
    }
    if args.verify:
        readings, reference = load(args.verify)
        predicted = network.predict((readings - x_mean) / x_std) * y_std + y_mean
        result["verify_mse"] = ((predicted - reference) ** 2).mean(axis=0).tolist()
        result["verify_r"] = [
            float(np.corrcoef(predicted[:, c], reference[:, c])[0, 1]) for c in range(3)
        ]
    print(json.dumps(result))


if __name__ == "__main__":
    main()
