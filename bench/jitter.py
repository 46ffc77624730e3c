"""How long does a fixed ~1 ms CPU-only task take here, over N seconds?

Measures the machine's scheduling stalls (VM steal, other processes), which
bound what any real-time loop on it can promise.

    python bench/jitter.py --seconds 10
"""

import argparse
import time

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    args = parser.parse_args()
    durations = []
    end = time.monotonic() + args.seconds
    while time.monotonic() < end:
        start = time.perf_counter()
        total = 0
        for i in range(20000):
            total += i
        durations.append(time.perf_counter() - start)
    ms = np.array(durations) * 1e3
    print(
        f"{ms.size} runs of a fixed task over {args.seconds:.0f} s: median {np.median(ms):.2f} ms, "
        f"p99 {np.percentile(ms, 99):.2f} ms, p99.9 {np.percentile(ms, 99.9):.2f} ms, "
        f"max {ms.max():.2f} ms; runs over 20 ms: {(ms > 20).sum()}"
    )


if __name__ == "__main__":
    main()
