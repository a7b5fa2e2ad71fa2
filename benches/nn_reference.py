"""Reference implementation of calflow's paper network for the `nn` benchmark.

scikit-learn's MLPRegressor with the same network and training as `calflow train --mode
paper`: hidden layers (50, 50), tanh, plain SGD with classical momentum 0.65, constant
learning rate, no weight decay, standardised inputs and outputs, a fixed number of epochs.

    python3 nn_reference.py TRAIN.csv --epochs 300 --learning-rate 0.1 --batch-size 32

Prints one JSON line: training seconds, inference samples per second (one call over all
rows), and the training MSE per axis.
"""

import argparse
import json
import time
import warnings

import numpy as np
from sklearn.exceptions import ConvergenceWarning
from sklearn.neural_network import MLPRegressor


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("table")
    parser.add_argument("--epochs", type=int, default=300)
    parser.add_argument("--learning-rate", type=float, default=0.1)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    data = np.loadtxt(args.table, delimiter=",", skiprows=1)
    readings, reference = data[:, 1:4], data[:, 4:7]
    x_mean, x_std = readings.mean(axis=0), readings.std(axis=0)
    y_mean, y_std = reference.mean(axis=0), reference.std(axis=0)
    x = (readings - x_mean) / x_std
    y = (reference - y_mean) / y_std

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
        # Run every epoch: no stopping on a stalled loss.
        n_iter_no_change=args.epochs + 1,
        tol=0.0,
        shuffle=True,
        random_state=args.seed,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        start = time.perf_counter()
        network.fit(x, y)
        train_seconds = time.perf_counter() - start

    start = time.perf_counter()
    predicted = network.predict(x) * y_std + y_mean
    infer_seconds = time.perf_counter() - start

    print(
        json.dumps(
            {
                "train_seconds": train_seconds,
                "epochs": network.n_iter_,
                "infer_samples_per_second": len(x) / infer_seconds,
                "train_mse": ((predicted - reference) ** 2).mean(axis=0).tolist(),
            }
        )
    )


if __name__ == "__main__":
    main()
