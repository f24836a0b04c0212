"""The project's install files declare what its code needs: pip ranges (setup.py), rosdep keys
(package.xml) and the system libraries that ``make install`` checks for (Makefile)."""
from __future__ import annotations

import ast
import importlib.util
import re
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PRODUCT = ("g2sr_core", "g2sr_ros", "msg_adapters", "launch")
# third-party top-level module -> (pip requirement, the setup.py extra that has it ("" = install_requires;
# None: ROS provides it), rosdep key in package.xml (None: an optional tool's, no key))
MODULES = {
    "torch": ("torch", "", "python3-pytorch-pip"),
    "numpy": ("numpy", "", "python3-numpy"),
    "cv2": ("opencv-python-headless", "", "python3-opencv"),
    "open3d": ("open3d", "", "python3-open3d-pip"),
    "rosbags": ("rosbags", "", "python3-rosbags-pip"),
    "mcap": ("mcap", "", "python3-mcap-pip"),  # g2sr-recover-bag
    "tqdm": ("tqdm", "", "python3-tqdm"),
    "filelock": ("filelock", "", "python3-filelock"),
    "yaml": ("PyYAML", "", "python3-yaml"),
    "pycolmap": ("pycolmap", "refine", None),  # g2sr-refine-poses only
    "rclpy": ("ros-jazzy-rclpy", "ros", "rclpy"),
    **{m: ("ros-jazzy-common-interfaces", "ros", m) for m in (
        "builtin_interfaces", "std_msgs", "std_srvs", "sensor_msgs", "geometry_msgs", "nav_msgs", "visualization_msgs",
        "diagnostic_msgs")},
    "rcl_interfaces": (None, None, "rcl_interfaces"),  # comes with rclpy
    # the launch file: full ROS only
    **{m: (None, None, m) for m in ("launch", "launch_ros", "ament_index_python")},
}
OWN = {"g2sr_core", "g2sr_ros", "msg_adapters"}
# libraries every Linux with a CPython has (glibc, the C++ runtime, zlib)
BASE_LIBS = re.compile(r"^(libc|libm|libdl|libpthread|librt|ld-linux.*|libstdc\+\+|libgcc_s|libz)\.so")


def _imported_modules() -> dict[str, str]:
    """Top-level names of every absolute import in the product code -> a file that imports it."""
    found: dict[str, str] = {}
    for top in PRODUCT:
        for path in (REPO / top).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                    [node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module else [])
                for name in names:
                    found.setdefault(name.split(".")[0], str(path.relative_to(REPO)))
    return found


def _setup_requirements() -> tuple[set[str], dict[str, set[str]]]:
    """(install_requires names, extra -> names) from setup.py's literal lists."""
    call = next(n for n in ast.walk(ast.parse((REPO / "setup.py").read_text()))
                if isinstance(n, ast.Call) and getattr(n.func, "id", None) == "setup")
    kw = {k.arg: ast.literal_eval(k.value) for k in call.keywords if k.arg in ("install_requires", "extras_require")}
    name = lambda req: re.split(r"[<>=!~\[; ]", req, maxsplit=1)[0]  # noqa: E731
    return {name(r) for r in kw["install_requires"]}, {e: {name(r) for r in reqs} for e, reqs in kw["extras_require"].items()}


def test_every_imported_package_is_declared_for_pip_and_rosdep():
    imported = {m: f for m, f in _imported_modules().items() if m not in OWN and m not in sys.stdlib_module_names}
    unknown = {m: f for m, f in imported.items() if m not in MODULES}
    assert not unknown, f"add these to setup.py, package.xml and MODULES here: {unknown}"
    required, extras = _setup_requirements()
    exec_depends = {e.text for e in ET.parse(REPO / "package.xml").getroot().iter("exec_depend")}
    for module in imported:
        pip_name, extra, rosdep_key = MODULES[module]
        if pip_name is not None:
            where = required if extra == "" else extras.get(extra, set())
            assert pip_name in where, f"{module} ({imported[module]}): {pip_name} is not in setup.py's {extra or 'install_requires'}"
        if rosdep_key is not None:
            assert rosdep_key in exec_depends, f"{module} ({imported[module]}): no <exec_depend>{rosdep_key}</exec_depend>"


def test_test_only_packages_are_not_product_requirements():
    required, extras = _setup_requirements()
    imported = set(_imported_modules())
    for pip_name in ("mcap-ros2-support", "pytest"):
        assert pip_name not in required and pip_name in extras["test"]
    assert "mcap_ros2" not in imported and "pytest" not in imported


def test_make_install_checks_for_every_system_library_open3d_loads():
    spec = importlib.util.find_spec("open3d")
    if spec is None or not spec.submodule_search_locations or shutil.which("readelf") is None:
        pytest.skip("needs open3d installed and readelf")
    folder = Path(list(spec.submodule_search_locations)[0])
    bundled = {p.name for p in folder.glob("*.so*")}
    needed = set()
    for lib in folder.glob("libOpen3D.so*"):
        out = subprocess.run(["readelf", "-d", str(lib)], capture_output=True, text=True, check=True).stdout
        needed |= set(re.findall(r"\(NEEDED\)\s+Shared library: \[([^\]]+)\]", out))
    assert needed, "libOpen3D lists no libraries: readelf's format changed?"
    system = {lib for lib in needed - bundled if not BASE_LIBS.match(lib)}
    makefile = (REPO / "Makefile").read_text()
    listed = set(re.findall(r"([\w.+-]+\.so\.\d+):[\w.+-]+", makefile))
    assert system <= listed, f"Makefile SYSTEM_LIBS lacks {sorted(system - listed)}"
