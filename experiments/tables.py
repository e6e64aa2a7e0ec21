"""Print a results file as the Markdown tables used in README.md.

    python -m experiments.tables bench_sim
"""

from __future__ import annotations

import json
import sys

from experiments.results_io import RESULTS, markdown_table

LAYOUTS = {
    "bench_sim": [
        ("batch", ["device", "batch", "n_devices", "steps_per_s", "compile_s"]),
        ("solver", ["device", "batch", "solver", "iterations", "ls_iterations",
                    "steps_per_s", "height_error_m"]),
    ],
}


def main(names: list[str]) -> None:
    for name in names:
        path = RESULTS / f"{name}.json"
        if not path.exists():
            raise SystemExit(f"{path} does not exist: run python -m experiments.{name} first")
        data = json.loads(path.read_text())
        for kind, cols in LAYOUTS.get(name, [(None, sorted(data["rows"][0]))]):
            rows = [r for r in data["rows"] if kind is None or r.get("kind") == kind]
            if rows:
                print(markdown_table(rows, cols), "\n")


if __name__ == "__main__":
    main(sys.argv[1:] or list(LAYOUTS))
