"""Per-scan latency of PlaceRecognizer.process over a long run: is it flat as the database grows?

    python bench/pipeline_latency.py --config=tiny --scans=3000
    python bench/pipeline_latency.py --config=small --scans=800 --mode=cf

Random-init weights and random scans (latency does not depend on either). Prints the median
latency per window of scans, the last/first window ratio, and how many shapes each search
kernel compiled (one per capacity bucket). "stages ms" is the sum of the module timings the
recognizer reports (each blocked until ready), the rest is Python / dispatch overhead.
"""

import time

import jax
import numpy as np
from absl import app, flags

from c2f_jax.config import get_config
from c2f_jax.model import Network
from c2f_jax.pipeline import PlaceRecognizer, RecognizerConfig

flags.DEFINE_string("config", "tiny", "Model preset.")
flags.DEFINE_integer("scans", 3000, "Scans streamed.")
flags.DEFINE_integer("window", 250, "Scans per reported window.")
flags.DEFINE_enum("mode", "cf", ["ad", "cf"], "Recognizer mode.")
flags.DEFINE_integer("points", 20000, "Points per random scan.")
_F = flags.FLAGS


def main(argv):
    del argv
    net = Network(get_config(_F.config))
    params = net.init(jax.random.key(0))
    rec = PlaceRecognizer(net, params, RecognizerConfig(mode=_F.mode, initial_capacity=64))
    rng = np.random.default_rng(0)
    base = rng.uniform([-50, -50, -3], [50, 50, 2], (_F.points, 3)).astype(np.float32)
    latency, staged, capacity = np.zeros(_F.scans), np.zeros(_F.scans), np.zeros(_F.scans, int)
    for i in range(_F.scans):
        scan = base + rng.normal(0, 0.5, base.shape).astype(np.float32)
        start = time.perf_counter()
        result = rec.process(scan)
        latency[i] = time.perf_counter() - start
        staged[i] = sum(result.timings.values())
        capacity[i] = rec.capacity
    print(f"config={_F.config} mode={_F.mode} scans={_F.scans} final capacity={rec.capacity}")
    print(f"{'scans':>12} {'capacity':>9} {'median ms':>10} {'p90 ms':>8} {'stages ms':>10}")
    medians = []
    for lo in range(0, _F.scans, _F.window):
        w = latency[lo : lo + _F.window] * 1e3
        medians.append(np.median(w))
        inside = np.median(staged[lo : lo + _F.window]) * 1e3
        cap, p90 = capacity[lo + len(w) - 1], np.percentile(w, 90)
        print(
            f"{lo:>5}-{lo + len(w) - 1:<6} {cap:>9} {medians[-1]:>10.2f} {p90:>8.2f} {inside:>10.2f}"
        )
    steady = medians[1:] if len(medians) > 2 else medians  # window 0 holds the first compiles
    print(f"last/first steady window median ratio: {steady[-1] / steady[0]:.2f}")
    print(
        f"compiled shapes: select {rec._kernels.select._cache_size()}, verify {rec._kernels.verify_at._cache_size()}"
    )


if __name__ == "__main__":
    app.run(main)
