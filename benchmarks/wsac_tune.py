"""Private WSAC tuning script: quality and speed on the paper's benchmark (until mapping/bench.py exists).

    nice python benchmarks/wsac_tune.py --scans 300 --sigma 0.03 --spurious 0.2 [--set c_l=12 m=16 ...]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from fixtures.world import NoiseModel, paper_world, poses_along_path, simulate_scan
from mapping import WSACParams, extract_lines
from mapping.fit import cramer_rao_bound


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scans", type=int, default=300)
    ap.add_argument("--sigma", type=float, default=0.03)
    ap.add_argument("--spurious", type=float, default=0.2)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--method", default="wsac")
    ap.add_argument("--set", nargs="*", default=[])
    args = ap.parse_args()
    kw = {}
    for item in args.set:
        key, value = item.split("=")
        kw[key] = type(getattr(WSACParams(), key))(value) if not isinstance(getattr(WSACParams(), key), str) else value
    params = WSACParams(sigma=args.sigma, **kw) if args.method == "wsac" else None
    world = paper_world()
    poses = poses_along_path(world, args.scans)
    angles = np.deg2rad(np.arange(361) * 0.5)
    noise = NoiseModel(sigma=args.sigma, spurious_fraction=args.spurious)
    rng = np.random.default_rng(args.seed)
    ids = [w.id for w in world.walls]
    stats = {i: dict(n15=0, det=0, lines=0, dr=[], da=[], crb_r=[], crb_a=[], clean=0, clean_on=0) for i in ids}
    false_lines = 0
    times = []
    for si, pose in enumerate(poses):
        sim = simulate_scan(world, pose, angles, noise, rng)
        t0 = time.perf_counter()
        lines = extract_lines(sim.ranges, angles, method=args.method, seed=si, params=params)
        times.append(time.perf_counter() - t0)
        used = np.zeros(len(lines), bool)
        for wid in ids:
            clean = (sim.wall_ids == wid) & ~sim.spurious
            nclean = int(clean.sum())
            st = stats[wid]
            st["clean"] += nclean
            if nclean < 2:
                continue
            r0, a0 = world.wall(wid).in_scan_frame(pose)
            matched = []
            for li, ln in enumerate(lines):
                da = abs(np.remainder(ln.alpha - a0 + np.pi, 2 * np.pi) - np.pi)
                owned = np.isin(ln.indices, np.flatnonzero(sim.wall_ids == wid)).sum()
                if da < 0.15 and abs(ln.r - r0) < 0.3 and owned >= max(3, 0.3 * ln.n_points):
                    matched.append(li)
            if nclean >= 15:
                st["n15"] += 1
            if matched:
                st["det"] += 1
                st["lines"] += len(matched)
                used[matched] = True
                best = max(matched, key=lambda li: np.isin(lines[li].indices, np.flatnonzero(clean)).sum())
                ln = lines[best]
                if nclean >= 15:
                    st["dr"].append(abs(ln.r - r0))
                    st["da"].append(abs(np.remainder(ln.alpha - a0 + np.pi, 2 * np.pi) - np.pi))
                    tr = sim.true_ranges[clean]
                    tp = angles[clean]
                    crb = cramer_rao_bound(tr * np.cos(tp), tr * np.sin(tp), args.sigma)
                    st["crb_r"].append(np.sqrt(crb[0, 0]))
                    st["crb_a"].append(np.sqrt(crb[1, 1]))
                    on = np.isin(np.flatnonzero(clean), np.concatenate([lines[li].indices for li in matched]))
                    st["clean_on"] += int(on.sum())
                    st["clean15"] = st.get("clean15", 0) + nclean
        false_lines += int((~used).sum())
    k = np.sqrt(2 / np.pi)  # mean |N(0, s)| = k s
    print("wall  n15  det%   l/det  |dr|mm crb*k  ratio  |da|mrad crb*k ratio  clean%")
    for wid in ids:
        st = stats[wid]
        if not st["n15"]:
            continue
        det = st["det"]
        dr, da = np.mean(st["dr"]) if st["dr"] else np.nan, np.mean(st["da"]) if st["da"] else np.nan
        cr, ca = k * np.mean(st["crb_r"]) if st["crb_r"] else np.nan, k * np.mean(st["crb_a"]) if st["crb_a"] else np.nan
        detected15 = len(st["dr"])
        print(
            f"{wid:4d} {st['n15']:4d} {100*detected15/st['n15']:6.2f} {st['lines']/max(det,1):6.3f}"
            f" {1e3*dr:7.1f} {1e3*cr:6.1f} {dr/cr:5.2f}  {1e3*da:7.2f} {1e3*ca:6.2f} {da/ca:5.2f}"
            f" {100*st['clean_on']/max(st.get('clean15',1),1):6.1f}"
        )
    ms = 1e3 * np.array(times)
    print(f"false lines/scan {false_lines/len(poses):.4f}; time ms median {np.median(ms):.3f} p99 {np.percentile(ms,99):.3f} max {ms.max():.3f}")


if __name__ == "__main__":
    main()
