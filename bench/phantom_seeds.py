"""Is ``Phantom.generate(seed)`` valid for every seed? Generates the seeds given (default 0-2999 and the
reserved held-out and validation lists), checks each as tests/test_targets.py does, and prints the
count of valid phantoms, of clear PhantomErrors and of any other exception (each of which is a bug).

    .venv/bin/python bench/phantom_seeds.py [--seeds 0-2999]
"""

from __future__ import annotations

import argparse
import collections
import time

from casog.sim.phantom import Phantom, PhantomError
from casog.sim.phantom_sets import HELD_OUT_PHANTOM_SEEDS, VALIDATION_PHANTOM_SEEDS, parse_phantom_seeds


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", default="0-2999")
    a = p.parse_args()
    seeds = sorted({*parse_phantom_seeds(a.seeds), *HELD_OUT_PHANTOM_SEEDS, *VALIDATION_PHANTOM_SEEDS})
    counts: collections.Counter[str] = collections.Counter()
    bifs: collections.Counter[int] = collections.Counter()
    t0 = time.process_time()
    for s in seeds:
        try:
            ph = Phantom.generate(s)
            ph.check()
            if len(ph.bifurcations_on_path()) < 3 or not ph.target_candidates():
                counts["valid but not of the default's kind"] += 1
            else:
                counts["valid"] += 1
                bifs[len(ph.bifurcations_on_path())] += 1
        except PhantomError as e:
            counts[f"PhantomError: {e}"] += 1
        except Exception as e:  # noqa: BLE001 - any other exception is what this script looks for
            counts[f"BUG {type(e).__name__}: {e}"] += 1
    print(f"{len(seeds)} seeds, {(time.process_time() - t0) / len(seeds):.3f} s of CPU each")
    for k, v in counts.most_common():
        print(f"  {v:6d}  {k}")
    print("  bifurcations on the correct path:", dict(sorted(bifs.items())))


if __name__ == "__main__":
    main()
