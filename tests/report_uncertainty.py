"""Print the figures of docs/uncertainty-robust.md (not a test; seeded, about 20 s).

    PYTHONPATH=. OPENBLAS_NUM_THREADS=1 python tests/report_uncertainty.py
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))

from worlds import FIXED, make_world  # noqa: E402

from calib.identify import CalibrationOptions, calibrate  # noqa: E402


def cross_validation() -> None:
    print("## CV (5 folds, 40 configurations x 9 rows) / validation (60 fresh configurations)")
    for unmodeled in (True, False):
        ratios, flags = [], 0
        for seed in range(10):
            world = make_world(seed, unmodeled)
            rng = np.random.default_rng(100 + seed)
            data, val = world.measure(rng, 40), world.measure(rng, 60)
            res = calibrate(world.robot, data, CalibrationOptions(fix=FIXED, cv=5, seed=seed), validation=val)
            ratios.append(res.cross_validation.position_rms_m / res.residuals["validation"]["position_rms_m"])
            flags += len(res.outliers)
        print(f"unmodeled={'default' if unmodeled else 'none'}: " + " ".join(f"{r:.3f}" for r in ratios)
              + f"  (range {min(ratios):.3f}-{max(ratios):.3f}); rows flagged in these clean runs: {flags}")


def coverage() -> None:
    print("## +-2 sigma coverage of the truth (kinematic parameters), unmodeled default, 10 seeds")
    hits = {"std": [], "std_sandwich": [], "std_bootstrap": []}
    for seed in range(10):
        world = make_world(seed, True)
        data = world.measure(np.random.default_rng(100 + seed), 40)
        res = calibrate(world.robot, data, CalibrationOptions(fix=FIXED, bootstrap=100, seed=seed))
        names = [n for n in res.free if not n.startswith("ct_")]
        for key in hits:
            std = getattr(res, key)
            hits[key] += [abs(res.beta[res.names.index(n)] - world.truth[res.names.index(n)]) < 2 * std[n]
                          for n in names]
    print("  " + ", ".join(f"{k}: {100 * np.mean(v):.0f} %" for k, v in hits.items()))


def spread() -> None:
    print("## std / Monte-Carlo std of the estimate over 150 fresh experiments (40 configurations), median")
    for scale in (1.0, 3.0):
        world = make_world(0, True, amplitude_scale=scale)
        rng = np.random.default_rng(5)
        est, cols = [], {"std_apriori": [], "std": [], "std_sandwich": []}
        for _ in range(150):
            res = calibrate(world.robot, world.measure(rng, 40), CalibrationOptions(fix=FIXED))
            names = [n for n in res.free if not n.startswith("ct_")]
            est.append([res.beta[res.names.index(n)] for n in names])
            for key, v in cols.items():
                v.append([getattr(res, key)[n] for n in names])
        mc = np.std(est, axis=0, ddof=1)
        ratios = {k: np.median(np.sqrt(np.mean(np.square(v), axis=0)) / mc) for k, v in cols.items()}
        print(f"  unmodeled x{scale:g}: " + ", ".join(f"{k} {r:.2f}" for k, r in ratios.items()))


def blunders() -> None:
    print("## 1 % of 540 rows (5) with a blunder; validation rms [um] on 60 fresh configurations")
    for magnitude in (0.02, 0.002):
        for unmodeled in (False, True):
            for seed in range(3):
                world = make_world(seed, unmodeled)
                rng = np.random.default_rng(300 + seed)
                data, val = world.measure(rng, 60), world.measure(rng, 60)
                bad = rng.choice(data.n_poses, 5, replace=False)
                u = rng.normal(size=(5, 3))
                p = data.p.copy()
                p[bad] += magnitude * u / np.linalg.norm(u, axis=1, keepdims=True)
                dirty = replace(data, p=p)
                runs = {
                    "clean": calibrate(world.robot, data, CalibrationOptions(fix=FIXED), validation=val),
                    "linear": calibrate(world.robot, dirty, CalibrationOptions(fix=FIXED), validation=val),
                    "huber": calibrate(world.robot, dirty, CalibrationOptions(fix=FIXED, loss="huber"),
                                       validation=val),
                }
                v = {k: 1e6 * r.residuals["validation"]["position_rms_m"] for k, r in runs.items()}
                lines = sorted(int(x) for x in data.rows[bad])
                print(f"{1e3 * magnitude:g} mm, unmodeled={'default' if unmodeled else 'none'}, seed {seed}: "
                      f"clean {v['clean']:.1f}, linear {v['linear']:.1f}, huber {v['huber']:.1f} "
                      f"(huber/clean {v['huber'] / v['clean']:.3f}); blundered lines {lines}; "
                      f"flagged linear {sorted(runs['linear'].outliers)}, huber {sorted(runs['huber'].outliers)}, "
                      f"clean {sorted(runs['clean'].outliers)}")


if __name__ == "__main__":
    cross_validation()
    coverage()
    spread()
    blunders()
