"""`make demo`: generate the synthetic demo bag (deterministic) if needed, replay it, print metrics."""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Sequence

from g2sr_core.compiled import use_persistent_compile_cache

REPO = Path(__file__).resolve().parents[1]
DEMO_BAG = REPO / "bags" / "demo"
DEMO_OUT = REPO / "out" / "demo"
DEMO_GAP = 4  # frames between context views of the 10 fps demo sequence


def ensure_demo_bag(path: Path = DEMO_BAG) -> Path:
    if not (path / "metadata.yaml").exists():
        from g2sr_ros.demo_bag import write_demo_bag  # the bag writer: only when one is made

        print(f"generating the demo bag at {path}")
        write_demo_bag(path)
    return path


def main(argv: Sequence[str] | None = None) -> int:
    from g2sr_ros.replay import ReplayOptions, print_table, run_replay

    use_persistent_compile_cache()
    bag = ensure_demo_bag()
    opts = ReplayOptions(bag=bag, out=DEMO_OUT, views=2, context_gap=DEMO_GAP)
    summary = run_replay(opts)
    print_table(summary)
    print(f"results in {DEMO_OUT}: metrics.json, splats.ply, mesh.ply, output/ (MCAP bag of the node's topics)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
