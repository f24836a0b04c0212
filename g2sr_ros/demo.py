"""`make demo`: generate the synthetic demo bag (deterministic) if needed, replay it, print metrics."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

from g2sr_core.compiled import use_persistent_compile_cache

REPO = Path(__file__).resolve().parents[1]
DEMO_BAG = REPO / "bags" / "demo"
DEMO_OUT = REPO / "out" / "demo"
DEMO_GAP = 4  # frames between context views of the 10 fps demo sequence


def ensure_demo_bag(path: Path = DEMO_BAG) -> Path:
    """The demo bag at path, made there first if missing. FileExistsError when something else is there."""
    if not (path / "metadata.yaml").exists():
        from g2sr_ros.demo_bag import write_demo_bag  # the bag writer: only when one is made

        if path.exists() or path.is_symlink():
            raise FileExistsError(f"{path} exists and is not the demo bag (no metadata.yaml): move it away, "
                                  "and the demo bag is made there")

        print(f"generating the demo bag at {path}")
        write_demo_bag(path)
    return path


def main(argv: Sequence[str] | None = None) -> int:
    argparse.ArgumentParser(prog="python -m g2sr_ros.demo", description=__doc__).parse_args(argv)  # --help; no options
    from g2sr_ros.replay import ReplayOptions, print_table, run_replay

    use_persistent_compile_cache()
    try:
        bag = ensure_demo_bag()
        summary = run_replay(ReplayOptions(bag=bag, out=DEMO_OUT, views=2, context_gap=DEMO_GAP))
    except (ValueError, OSError) as err:
        print(f"g2sr demo: {err}", file=sys.stderr)
        return 1
    print_table(summary)
    print(f"results in {DEMO_OUT}: metrics.json, splats.ply, mesh.ply, output/ (MCAP bag of the node's topics)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
