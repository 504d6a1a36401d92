"""Certificates of sensor designs (`oed.certify`): the design's Psi, the lower bound, the gap and the seconds.

    python benchmarks/bench_certificate.py [--quick]

For Fig. 2a, Fig. 2b, Fig. 2a with a fourth sensor (s4 at [0.1, 0.3], as cases/studies/fig2a_4sensors.toml, on
the default grid) and Fig. 2a at max_speed 0.2, each designed by `oed run`'s default route (the global phase,
its best optimum converged), then certified on the automatic grid and on that grid halved once
(`refine = 1`, whose bound is never below the first by construction). Goal (issue 27): a gap below 0.5 in
Psi_D on Fig. 2a in under 30 s. `--quick`: the first grid only.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import re
import time
from pathlib import Path

import numpy as np
import scipy

import oed
from oed.certificate import CertifyOptions, certify

ROOT = Path(__file__).resolve().parents[1]
FOURTH = '\n[[sensors]]\nname = "s4"\nstatic = [0.1, 0.3]\n'


def cases() -> list[tuple[str, str]]:
    fig2a = (ROOT / "cases" / "fig2a.toml").read_text()
    fig2b = (ROOT / "cases" / "fig2b.toml").read_text()
    four = fig2a.replace("\n[design]\n", FOURTH + "\n[design]\n", 1)
    slow = re.sub(r"max_speed = 0\.7", "max_speed = 0.2", fig2a)
    return [("Fig. 2a", fig2a), ("Fig. 2b", fig2b), ("Fig. 2a, 4 sensors", four), ("Fig. 2a, max_speed 0.2", slow)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the first grid only")
    args = parser.parse_args()
    print(f"# oed certificate benchmark -- {datetime.datetime.now().isoformat(timespec='seconds')}")
    print(f"# python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}, "
          f"{platform.machine()}, {os.cpu_count()} cpus, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"# command: python benchmarks/bench_certificate.py{' --quick' if args.quick else ''}", flush=True)
    rows = []
    for title, text in cases():
        case = oed.parse_case(text, name=title)
        clock = time.perf_counter()
        result = oed.optimize(case)
        design_seconds = time.perf_counter() - clock
        problem = oed.design_problem(case)
        for refine in ([0] if args.quick else [0, 1]):
            cert = certify(problem, result, CertifyOptions(refine=refine))
            grid = cert.grid
            rows.append((title, f"{grid['cells'][0]} x {grid['cells'][1]}", grid["layers"], cert))
            print(f"{title} (designed in {design_seconds:.1f} s): {cert.describe()}", flush=True)
    print(f"# load average after: {os.getloadavg()[0]:.1f}")
    print()
    print("| case | design Psi_D | grid (cells, layers) | lower bound | gap | det M* / det M <= | error term | "
          "relaxed Psi_D | iterations | seconds |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for title, cells, layers, c in rows:
        print(f"| {title} | {c.psi:.4f} | {cells}, {layers} | {c.lower_bound:.4f} | {c.gap:.4f} | {c.ratio:.4f} | "
              f"{c.error_term:.4f} | {c.relaxed_psi:.4f} | {c.iterations} | {c.seconds:.1f} |")


if __name__ == "__main__":
    main()
