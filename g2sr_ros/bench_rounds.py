"""g2sr-bench-rounds: several g2sr-bench configurations in turn, for several rounds, and one table.

    g2sr-bench-rounds [--rounds 6] [--out DIR] [--overwrite] [--config LABEL=ARGS ...] [-- BENCH_ARGS ...]

A box whose speed drifts (this project's 2-core CPU box: up to 1.5x within minutes) cannot be
measured by one run per configuration one after the other: the configurations are run in turn, each
in its own process (as ``g2sr-bench`` alone: kernels loaded, warm-up windows, timed windows), and the
table gives every run's RPS beside the medians over the runs. Default configurations: 2-view, 3-view
pairs, 3-view pairs in sliding keyframe windows, 3-view joint; ``--config LABEL=ARGS`` replaces them
(e.g. ``--config "2-view=--views 2"``). Arguments after ``--`` go to every run (``--synthetic``,
``--device cuda``, ``--bag BAG``, ...). Each run's report lands in ``DIR/round<R>_<C>.json`` and the
table in ``DIR/rounds.md``.
"""
from __future__ import annotations

import argparse
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Callable, Sequence

from g2sr_core.profiling import median

DEFAULT_CONFIGS = {
    "2-view": "--views 2",
    "3-view pairs": "--views 3",
    "3-view pairs, sliding": "--views 3 --sliding",
    "3-view joint": "--views 3 --three-view-mode joint",
}
STAGES = ("detect", "flow", "track", "triangulate", "total", "render", "tsdf")


class RunFailed(RuntimeError):
    """A g2sr-bench run exited non-zero; carries its command, exit status and the end of its stderr."""


def bench_command(args: Sequence[str], common: Sequence[str], json_path: Path) -> list[str]:
    return [sys.executable, "-m", "g2sr_ros.bench", *args, *common, "--json", str(json_path)]


def run_rounds(configs: dict[str, list[str]], rounds: int, out: Path, common: Sequence[str] = (),
               log: Callable[[str], None] = print) -> dict[str, list[dict]]:
    """Each configuration in turn, ``rounds`` times -> label -> its runs' reports, in run order.
    Raises RunFailed at the first run that fails (the reports so far are in ``RunFailed.reports``)."""
    out.mkdir(parents=True, exist_ok=True)
    reports: dict[str, list[dict]] = {label: [] for label in configs}
    for r in range(1, rounds + 1):
        for c, (label, args) in enumerate(configs.items()):
            path = out / f"round{r}_{c}.json"
            cmd = bench_command(args, common, path)
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                err = RunFailed(f"{shlex.join(cmd)} exited {proc.returncode}:\n{proc.stderr[-2000:]}")
                err.reports = reports
                raise err
            reports[label].append(json.loads(path.read_text()))
            log(f"round {r}/{rounds}  {label}: {reports[label][-1]['rps']:.2f} RPS")
    return reports


def _span(values: Sequence[float], fmt: str = "{:.1f}") -> str:
    lo, hi = min(values), max(values)
    return fmt.format(lo) if fmt.format(lo) == fmt.format(hi) else f"{fmt.format(lo)}–{fmt.format(hi)}"


def summarize(reports: dict[str, list[dict]]) -> str:
    """A markdown table: each run's RPS and their median, stage medians over the runs (ms), peak
    memory, surfels per window and the dense baseline's RPS and ratio, one column per configuration."""
    labels = [label for label, runs in reports.items() if runs]
    if not labels:
        return "no completed runs\n"
    first = reports[labels[0]][0]
    cols = {label: reports[label] for label in labels}

    def row(name: str, cell: Callable[[list[dict]], str]) -> str:
        return f"| {name} | " + " | ".join(cell(runs) for runs in cols.values()) + " |"

    def rps(runs: list[dict]) -> str:
        each = " / ".join(f"{r['rps']:.2f}" for r in runs)
        return f"{each}, **median {median([r['rps'] for r in runs]):.2f}**" if len(runs) > 1 else each

    def stage_names(runs: list[dict]) -> list[str]:  # TSDF is missing where Open3D is
        return [s for s in STAGES if all(s in r["per_stage_ms"] for r in runs)]

    def stages(runs: list[dict]) -> str:
        return " / ".join(f"{median([r['per_stage_ms'][s] for r in runs]):.1f}" for s in stage_names(runs))

    heads = {tuple(stage_names(runs)) for runs in cols.values()}
    stage_label = " / ".join(heads.pop()) if len(heads) == 1 else "stages (per column: " + "; ".join(
        " / ".join(stage_names(runs)) for runs in cols.values()) + ")"
    lines = [
        f"{first['machine']}, device {first['device']}, {first['size']}, frames {first['frames']}, "
        f"{first['windows']} timed windows per run, {max(len(r) for r in cols.values())} rounds",
        "",
        "| | " + " | ".join(labels) + " |",
        "|---|" + "---|" * len(labels),
        row("RPS, each run", rps),
        row(f"{stage_label}, median ms", stages),
        row("peak memory, MB", lambda runs: _span([r["peak_mem_mb"] for r in runs])),
        row("surfels per window", lambda runs: _span([r["splats_per_window"] for r in runs], "{:,.1f}")),
        row("new surfels per window", lambda runs: _span([r["new_splats_per_window"] for r in runs], "{:,.1f}")),
        row("dense baseline RPS (g2sr / dense)", lambda runs: f"{_span([r['dense_baseline']['rps'] for r in runs], '{:.2f}')} "
            f"({_span([r['g2sr_over_dense_rps'] for r in runs], '{:.2f}')})"),
        row("kernels ready, s", lambda runs: _span([r["compile_s"] for r in runs])),
    ]
    return "\n".join(lines) + "\n"


def parse_configs(items: Sequence[str]) -> dict[str, list[str]]:
    """LABEL=ARGS items -> label -> argument list; ValueError for an item without a label."""
    configs: dict[str, list[str]] = {}
    for item in items:
        label, sep, args = item.partition("=")
        if not sep or not label.strip():
            raise ValueError(f"--config {item!r} is not LABEL=ARGS")
        configs[label.strip()] = shlex.split(args)
    return configs


REPORT_NAME = re.compile(r"round\d+_\d+\.json")  # one run's report (run_rounds), not a user's roundtrip.json


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    common: list[str] = []
    if "--" in argv:
        cut = argv.index("--")
        argv, common = argv[:cut], argv[cut + 1:]
    p = argparse.ArgumentParser(prog="g2sr-bench-rounds", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=6)
    p.add_argument("--out", type=Path, default=Path("out/bench_rounds"), help="reports and the table go here")
    p.add_argument("--config", action="append", default=[], metavar="LABEL=ARGS",
                   help="a configuration: its label and its g2sr-bench arguments (repeatable; default: "
                        + "; ".join(f"{k}={v}" for k, v in DEFAULT_CONFIGS.items()) + ")")
    p.add_argument("--overwrite", action="store_true", help="replace the results of an earlier run in --out")
    a = p.parse_args(argv)
    if a.rounds < 1:
        p.error(f"--rounds must be >= 1, got {a.rounds}")
    if a.out.exists() and not a.out.is_dir():
        p.error(f"--out {a.out} is a file; name a folder")
    earlier = sorted(f for f in a.out.glob("round*_*.json") if REPORT_NAME.fullmatch(f.name)) if a.out.is_dir() else []
    earlier += [f for f in (a.out / "rounds.md",) if f.exists()]
    if earlier and not a.overwrite:  # a rerun (even a failing one) replaced them, or mixed its reports with them
        p.error(f"--out {a.out} holds an earlier run's results ({len(earlier)} files); pass --overwrite to replace them")
    try:
        configs = parse_configs(a.config) if a.config else {k: shlex.split(v) for k, v in DEFAULT_CONFIGS.items()}
    except ValueError as exc:
        p.error(str(exc))
    for f in earlier:  # --overwrite: this run's reports only, never mixed with the earlier ones
        f.unlink()
    status = 0
    try:
        reports = run_rounds(configs, a.rounds, a.out, common)
    except RunFailed as exc:
        print(f"g2sr-bench-rounds: {exc}", file=sys.stderr)
        reports, status = exc.reports, 1
    table = summarize(reports)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "rounds.md").write_text(table)
    print(table)
    return status


if __name__ == "__main__":
    sys.exit(main())
