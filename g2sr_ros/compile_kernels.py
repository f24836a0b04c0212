"""g2sr-compile-kernels: fill the kernel store before a robot's first start (README Set-up).

Builds the reconstructor that ``g2sr-node`` builds from the same parameters file and runs its warm-up
for each window size, so that the node then loads its kernels in seconds instead of compiling them for
minutes at its first start (e.g. run it once when the robot's software image is built, on the same
kind of CPU / GPU: the store is keyed by torch, Python, the CPU's vector ISA and this package's code).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Sequence

import yaml

from g2sr_core.compiled import Kernels, kernel_store_dir, use_persistent_compile_cache, will_compile
from g2sr_ros.node_config import PARAMETER_NAMES, NodeConfig, unknown_parameters


def _flatten(params: dict, prefix: str = "") -> dict[str, Any]:
    """Nested mappings as rcl reads them: {"a": {"b": 1}} -> {"a.b": 1}."""
    flat: dict[str, Any] = {}
    for key, value in params.items():
        name = f"{prefix}{key}"
        flat.update(_flatten(value, name + ".") if isinstance(value, dict) else {name: value})
    return flat


def load_node_parameters(path: Path, node_name: str = "g2sr") -> dict[str, Any]:
    """The parameters ``node_name`` gets from a ROS 2 parameters file, merged as the node's own loading does:
    the ``/**`` wildcard's ``ros__parameters``, then the node's own section's over them."""
    try:
        data = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as err:  # a binary file: the decode error named no file
        raise ValueError(f"{path}: not valid YAML: {err}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: not a ROS 2 parameters file (a mapping of node names)")
    merged: dict[str, Any] = {}
    found = False
    for key in ("/**", node_name, f"/{node_name}"):
        section = data.get(key)
        if isinstance(section, dict) and isinstance(section.get("ros__parameters"), dict):
            merged.update(_flatten(section["ros__parameters"]))
            found = True
    if not found:
        raise ValueError(f"{path}: no '{node_name}: ros__parameters:' section (found {sorted(map(str, data))})")
    return merged


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="g2sr-compile-kernels", description=__doc__.split("\n\n")[0])
    ap.add_argument("--params-file", type=Path, help="the node's parameters file (default: the node's defaults)")
    ap.add_argument("--node-name", default="g2sr", help="the node's section in the file (default: g2sr)")
    ap.add_argument("--views", type=int, nargs="+", choices=(2, 3),
                    help="window sizes to compile for (default: the file's window_size)")
    args = ap.parse_args(argv)
    use_persistent_compile_cache()
    try:
        params = load_node_parameters(args.params_file, args.node_name) if args.params_file else {}
        unknown = unknown_parameters(params)
        if unknown:  # as the node: it declares only its own parameters and warns about the rest
            print(f"g2sr-compile-kernels: warning: ignoring parameters that g2sr-node does not have (misspelt?): "
                  f"{', '.join(unknown)}", file=sys.stderr)
        config = NodeConfig.from_mapping({k: v for k, v in params.items() if k in PARAMETER_NAMES})
    except (OSError, ValueError, yaml.YAMLError) as err:  # NodeConfig refuses bad values with a ValueError
        print(f"g2sr-compile-kernels: {err}", file=sys.stderr)
        return 2
    if not will_compile(True):
        print("g2sr-compile-kernels: kernels are not compiled in this environment (G2SR_COMPILE_KERNELS=0)")
        return 0
    from g2sr_core.pipeline import Reconstructor  # heavy: after the arguments are known to be good

    try:
        reconstructor = Reconstructor(config.reconstructor_config())
    except (ValueError, RuntimeError, OSError) as err:  # e.g. device cuda without a GPU, unreadable weights
        print(f"g2sr-compile-kernels: {err}", file=sys.stderr)
        return 2
    for views in args.views or [config.window_size]:
        seconds = reconstructor.warm_up(views)
        print(f"{views}-view windows: kernels ready in {seconds:.1f} s")
    failed = Kernels.failed()
    for name, reason in failed.items():
        print(f"g2sr-compile-kernels: compiling {name} failed ({reason}); the node will run it uncompiled", file=sys.stderr)
    if failed:
        return 1
    store = kernel_store_dir()
    print(f"kernel store: {store}" if store else
          "no kernel store (G2SR_KERNEL_STORE=off, or this torch has no ahead-of-time compile): each start compiles")
    return 0


if __name__ == "__main__":
    sys.exit(main())
