"""Bridging the smoothed track between accepted fixes (g2cl.position.bridge), off against on.

    python -m benchmarks.bench_bridge                       # naip-xt's flights, bridges of 30 s
    python -m benchmarks.bench_bridge --region banepa-xp --bridge 20

The region's simulated flights (bench_track's, over its test blocks), its row-8 model
(``benchmarks/tracking.region_model``), fixes from the dense matcher on the map (bench_map_register's
flight setting), tracked twice in one run: with the filter's defaults, and with ``bridge_s``
set. Prints the pooled errors of both, the share of frames within 50 m and, for the smoothed
frames still 50 m or more off, where in their flight they lie (on a wrong fix, between fixes,
before the first or after the last), into ``benchmarks/results/bridge_REGION.md``. The bridge
length (30 s: six frames at bench_track's 5 s) was set before this benchmark first ran and is
not tuned on it.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import pandas as pd

from .measure import machine, publish
from .tracking import FLIGHTS, RESULTS, fly_flights, log, pooled, pooled_rows, region_model, run_tracking, within_50m


def far_frames(frames: pd.DataFrame, far_m: float = 50.0) -> list[str]:
    """Where the smoothed frames ``far_m`` or more off lie in their flights: on a fix the filter
    used (that fix wrong), between two used fixes (with the gap in frames), before a flight's
    first used fix or after its last."""
    from geotiles.geodesy import haversine_m

    kinds: dict[str, list] = {"on a wrong fix": [], "between fixes": [], "before the first fix": [],
                              "after the last fix": [], "in a flight without a fix": []}
    for _, flight in frames.groupby("sequence_id", sort=False):
        flight = flight.sort_values("frame")
        error = haversine_m(flight["smoothed_lon"], flight["smoothed_lat"], flight["true_lon"],
                            flight["true_lat"])
        used = np.flatnonzero(flight["fix_used"].to_numpy(bool))
        for row in np.flatnonzero(error >= far_m):
            if not len(used):
                kinds["in a flight without a fix"].append(row)
            elif row in used:
                kinds["on a wrong fix"].append(f"{error[row]:.0f} m")
            elif row < used[0]:
                kinds["before the first fix"].append(row)
            elif row > used[-1]:
                kinds["after the last fix"].append(row)
            else:
                gap = used[used > row][0] - used[used < row][-1]
                kinds["between fixes"].append(f"gap {gap}")
    count = sum(len(v) for v in kinds.values())
    lines = [f"Smoothed frames {far_m:g} m or more off: {count}, of them"]
    lines += [f"- {kind}: {len(found)}" + (f" ({', '.join(map(str, found))})"
                                           if found and isinstance(found[0], str) else "")
              for kind, found in kinds.items() if found]
    return lines + [""]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--region", default="naip-xt", choices=sorted(FLIGHTS))
    parser.add_argument("--bridge", type=float, default=30.0, help="bridge_s, seconds")
    parser.add_argument("--matcher", default="dense", help="dense | sift")
    parser.add_argument("--against", default="map", help="map | tiles")
    args = parser.parse_args(argv)
    from g2cl.position.sequences import index_sequences
    from g2cl.position.settings import RegisterConfig, TrackConfig

    data, checkpoint = region_model(args.region)
    fly_flights(args.region, data)
    config = TrackConfig(max_speed_m_s=FLIGHTS[args.region]["max_speed_m_s"])
    register = RegisterConfig(matcher=args.matcher, against=args.against)
    command = (f"python -m benchmarks.bench_bridge --region {args.region} --bridge {args.bridge:g} "
               f"--matcher {args.matcher} --against {args.against}")
    lines = [f"# Bridging between fixes: {args.region}", "", f"Command: `{command}`", "",
             f"Machine: {machine().header()}", "",
             f"bench_track's flights over the test blocks ({FLIGHTS[args.region]}), the row-8 "
             f"model, fixes from {args.matcher} on the {args.against}, k = 5; the same run tracks "
             "them without and with bridges (only the smoothed estimate can change).", ""]
    for label, bridge in (("no bridge (the default)", 0.0), (f"bridges of {args.bridge:g} s", args.bridge)):
        frames, _, seconds, _ = run_tracking(checkpoint, data, index_sequences,
                                             dataclasses.replace(config, bridge_s=bridge), register=register)
        within = within_50m(frames)
        lines += [f"## {label}: {frames['registered'].mean():.1%} of {len(frames)} frames registered",
                  "", *pooled_rows(pooled(frames)), "",
                  f"Within 50 m: filtered {within['filtered']:.1%}, smoothed {within['smoothed']:.1%} "
                  f"of the frames ({seconds / len(frames) * 1e3:.0f} ms per frame).", ""]
        lines += far_frames(frames)
        log(f"{args.region}, {label}: smoothed within 50 m {within['smoothed']:.1%}")
    publish(RESULTS / f"bridge_{args.region}.md", lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
