"""Atlas generation time on this machine (issue 3 target: 40 subjects in <= 2 min on 2 cores).

    python benchmarks/bench_atlas.py [--subjects 40] [--ct-subjects 40]

Generates the atlas twice into a scratch folder, label maps only (what the built-in cache holds;
a case regenerates its subject's CT) and with CTs (what `atlas generate` writes), and prints a
Markdown table of wall-clock seconds.
"""

import argparse
import tempfile
import time
from pathlib import Path

from fracture_reduction.logic.simulation.atlas import generate_atlas
from machine import describe


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--subjects", type=int, default=40)
    parser.add_argument("--ct-subjects", type=int, default=40)
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as scratch:
        for label, count, with_ct in (("label maps only", args.subjects, False), ("label maps + CT", args.ct_subjects, True)):
            start = time.perf_counter()
            folder = generate_atlas(Path(scratch) / f"atlas-{with_ct}", count, 0, with_ct=with_ct)
            seconds = time.perf_counter() - start
            size = sum(p.stat().st_size for p in folder.iterdir()) / 1e6
            rows.append(f"| {label} | {count} | {seconds:.1f} | {seconds / count:.2f} | {size:.0f} |")
    print(f"machine: {describe()}; 1.0 mm grid, pelvis + 30 mm\n")
    print("| atlas | subjects | seconds | s / subject | MB on disk |\n|---|---|---|---|---|")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
