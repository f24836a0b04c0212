"""g2sr-refine-poses: re-estimate a posed RGB-D folder's colour-camera poses from its colour images alone.

    g2sr-refine-poses FOLDER OUT_POSES [--intrinsics fx,fy,cx,cy] [--depth-extrinsic=TX,TY,TZ[,RX,RY,RZ]]
                      [--layout auto|g2sr|tum] [--refine-focal] [--overlap N] [--workdir DIR] [--json OUT] [--overwrite] [--verbose]

Why: G2SR triangulates from the images and trusts the poses; poses that disagree with the images
by a degree (depth-tracked trajectories such as KinectFusion's, see ``g2sr-check-poses``) cap its
accuracy whatever the frontend does. This tool makes the poses consistent with the colour images
without touching depth, so scoring against the depth afterwards stays fair.

Method (COLMAP through pycolmap, install the ``refine`` extra): SIFT features, sequential matching
(``--overlap`` neighbours plus quadratic overlap), incremental structure-from-motion with the given
pinhole intrinsics held fixed (with ``--refine-focal`` a final global bundle adjustment refines the
focal lengths too and the tool prints the intrinsics to build the bag with). The model is brought into the source poses' frame and metric scale by
a Sim(3) fit: rotation from the camera orientations, scale and translation from the centres. Frames
the SfM did not register keep their source pose, moved by the correction of the nearest registered
frame, so every frame of the folder keeps a pose; the summary counts them.

A frame with an image but no source pose gets the SfM pose when it registers. The source poses are read as ``g2sr-make-bag`` reads them (with ``--depth-extrinsic`` they are the depth
camera's and are converted to the colour camera first). OUT_POSES is in the g2sr ``poses.txt``
layout: line i = frame i's colour-camera-to-world 4x4, row-major; pass it to
``g2sr-make-bag --color-poses``.
"""
from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from g2sr_core.files import check_result_file, json_text, write_text_atomically
from g2sr_ros.make_bag import (Source, _extrinsic_arg, _intrinsics_arg, _K_from_values, _pose_ok, color_pose, detect_layout,
                                load_g2sr, load_tum)


@dataclass
class RefinedPoses:
    poses: list[Optional[np.ndarray]]  # [4, 4] colour camera-to-world per source frame; None = no pose at all
    K: np.ndarray  # [3, 3] colour intrinsics the poses go with
    registered: int  # frames the SfM registered (with or without a source pose)
    scale: float  # source metres per SfM unit
    centre_shift_m: float  # median distance between refined and source camera centres (registered frames)
    rotation_shift_deg: float  # median angle between refined and source orientations (registered frames)
    reprojection_px: float  # SfM mean reprojection error


def source_color_poses(src: Source) -> list[Optional[np.ndarray]]:
    """The folder's poses as colour camera-to-world (None where missing or not a rigid transform)."""
    return [color_pose(src, spec.T_world_cam) if _pose_ok(spec.T_world_cam) else None for spec in src.frames]


def _import_pycolmap():
    try:
        import pycolmap
    except ImportError as exc:  # optional dependency: say how to get it
        raise RuntimeError("g2sr-refine-poses needs pycolmap: pip install 'g2sr-ros[refine]'") from exc
    return pycolmap


@dataclass
class SfmResult:
    poses: dict[int, np.ndarray]  # image index -> camera-to-SfM-world [4, 4] (registered images of the largest model)
    K: np.ndarray  # [3, 3] the intrinsics the poses go with (the given ones, or with the focal length refined)
    reprojection_px: float  # mean reprojection error
    points: int  # 3D points in the model


WORKDIR_MARK = ".g2sr-refine-poses"  # in a --workdir this tool made: its database and model may be replaced


def check_workdir(workdir: Path) -> None:
    """ValueError when workdir holds a COLMAP database or model this tool did not make: a reused
    workdir's database was deleted, whoever had made it."""
    if not (workdir / WORKDIR_MARK).exists():
        foreign = [name for name in ("database.db", "sparse") if (workdir / name).exists()]
        if foreign:
            raise ValueError(f"--workdir {workdir} holds {' and '.join(foreign)} that this tool did not make (or a version "
                             f"before the {WORKDIR_MARK} mark did: remove them); give --workdir a folder of its own")


def claim_workdir(workdir: Path) -> None:
    """check_workdir, then mark workdir as this tool's."""
    check_workdir(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    (workdir / WORKDIR_MARK).touch()


def run_sfm(images: Sequence[Path], K: np.ndarray, workdir: Path, overlap: int, refine_focal: bool = False,
            threads: int = -1, verbose: bool = False) -> SfmResult:
    """Incremental SfM of ``images`` with one pinhole camera K held fixed; with ``refine_focal`` a final
    global bundle adjustment (Cauchy loss) also refines fx, fy (the principal point stays)."""
    pycolmap = _import_pycolmap()
    if not verbose:  # COLMAP logs every image and bundle adjustment at INFO
        pycolmap.logging.minloglevel = pycolmap.logging.WARNING
    claim_workdir(workdir)
    image_dir = workdir / "images"
    image_dir.mkdir(parents=True, exist_ok=True)
    names = []
    for i, path in enumerate(images):  # index-named links: COLMAP orders sequential matching by name
        name = f"{i:06d}{path.suffix.lower()}"
        link = image_dir / name
        if link.is_symlink():  # a reused --workdir: an earlier run's link may point at another folder's image
            link.unlink()
        elif link.exists():
            raise ValueError(f"{link} is not a link this tool made; give --workdir a folder of its own")
        link.symlink_to(path.resolve())
        names.append(name)
    database = workdir / "database.db"
    if database.exists():
        database.unlink()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = ",".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = threads
    pycolmap.extract_features(database, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = overlap
    pairing.quadratic_overlap = True
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads
    pycolmap.match_sequential(database, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu)
    mapping = pycolmap.IncrementalPipelineOptions()
    # the calibration is held while the model grows (short early baselines cannot constrain it)
    mapping.ba_refine_focal_length = False
    mapping.ba_refine_principal_point = False
    mapping.ba_refine_extra_params = False
    mapping.multiple_models = False
    mapping.num_threads = threads
    models = pycolmap.incremental_mapping(database, image_dir, workdir / "sparse", options=mapping)
    if not models:
        raise RuntimeError("structure-from-motion registered no model (too few matches between the images)")
    model = max(models.values(), key=lambda r: r.num_reg_images())
    if refine_focal:
        ba = pycolmap.BundleAdjustmentOptions()
        ba.refine_focal_length, ba.refine_principal_point, ba.refine_extra_params = True, False, False
        ba.print_summary = False
        ba.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
        pycolmap.bundle_adjustment(model, ba)
    fx, fy, cx, cy = (float(v) for v in next(iter(model.cameras.values())).params)
    if not (np.isfinite([fx, fy, cx, cy]).all() and fx > 0 and fy > 0):
        raise RuntimeError(f"bundle adjustment diverged (focal lengths {fx:.4g}, {fy:.4g})")
    index = {name: i for i, name in enumerate(names)}
    poses = {}
    for image in model.images.values():
        if image.has_pose:
            cam_from_world = np.vstack([np.asarray(image.cam_from_world().matrix()), [0.0, 0.0, 0.0, 1.0]])  # [4, 4]
            poses[index[image.name]] = np.linalg.inv(cam_from_world)
    return SfmResult(poses, _K_from_values(fx, fy, cx, cy), float(model.compute_mean_reprojection_error()), model.num_points3D())


def _rotation_angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def _project_to_so3(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def align_sfm_to_source(sfm: dict[int, np.ndarray], source: Sequence[Optional[np.ndarray]]) -> tuple[float, np.ndarray, np.ndarray, float, float]:
    """Sim(3) source_from_sfm -> (scale, R [3, 3], t [3], median rotation residual deg, median centre residual m).

    The rotation is the chordal mean of R_source R_sfmᵀ over all frames (orientations pin it down far
    better than the centres of a short, nearly planar trajectory would), refitted without frames beyond
    3x the median residual; scale and translation are then the least-squares fit of the centres, refitted
    the same way. Only the source's metric scale and frame are taken, never its local shape."""
    idx = [i for i in sorted(sfm) if source[i] is not None]
    if len(idx) < 3:
        raise RuntimeError(f"only {len(idx)} registered frames have a source pose: cannot fit the Sim(3)")
    rel = np.stack([source[i][:3, :3] @ sfm[i][:3, :3].T for i in idx])  # [n, 3, 3]
    keep = np.ones(len(idx), dtype=bool)
    for _ in range(2):
        R = _project_to_so3(rel[keep].sum(0))
        rot_res = np.array([_rotation_angle_deg(R.T @ Ri) for Ri in rel])
        keep = rot_res <= max(1.0, 3.0 * np.median(rot_res))
    c_sfm = np.stack([R @ sfm[i][:3, 3] for i in idx])
    c_src = np.stack([source[i][:3, 3] for i in idx])
    keep = np.ones(len(idx), dtype=bool)
    for _ in range(3):
        ms, mt = c_sfm[keep].mean(0), c_src[keep].mean(0)
        spread = ((c_sfm[keep] - ms) ** 2).sum()
        if not spread > 0:
            raise RuntimeError("the registered cameras do not move: the SfM scale is undefined")
        scale = float(((c_sfm[keep] - ms) * (c_src[keep] - mt)).sum() / spread)
        t = mt - scale * ms
        err = np.linalg.norm(scale * c_sfm + t - c_src, axis=1)
        keep = err <= max(0.01, 3.0 * np.median(err))
    if not scale > 0:
        raise RuntimeError(f"the SfM trajectory does not fit the source trajectory (scale {scale:.3g})")
    return scale, R, t, float(np.median(rot_res)), float(np.median(err))


def refine_poses(src: Source, workdir: Path, overlap: int = 10, refine_focal: bool = False, verbose: bool = False) -> RefinedPoses:
    source = source_color_poses(src)
    usable = [i for i, spec in enumerate(src.frames) if spec.color.is_file()]  # a frame without a source pose may still register
    if len(usable) < 3 or sum(source[i] is not None for i in usable) < 3:
        raise ValueError(f"{len(usable)} frames have an image, {sum(T is not None for T in source)} a pose: too few to refine")
    result = run_sfm([src.frames[i].color for i in usable], src.K, workdir, overlap, refine_focal, verbose=verbose)
    sfm = {usable[j]: T for j, T in result.poses.items()}
    scale, R, t, rot_res, centre_res = align_sfm_to_source(sfm, source)
    refined: list[Optional[np.ndarray]] = [None] * len(source)
    for i, T in sfm.items():
        out = np.eye(4)
        out[:3, :3] = R @ T[:3, :3]
        out[:3, 3] = scale * (R @ T[:3, 3]) + t
        refined[i] = out
    both = [i for i in sorted(sfm) if source[i] is not None]  # registered and with a source pose
    for i, T in enumerate(source):  # unregistered: source pose moved by the nearest registered frame's correction
        if refined[i] is None and T is not None:
            j = min(both, key=lambda r: abs(r - i))
            refined[i] = refined[j] @ np.linalg.inv(source[j]) @ T
    return RefinedPoses(refined, result.K, len(sfm), scale, centre_res, rot_res, result.reprojection_px)


def write_poses(path: Path, poses: Sequence[Optional[np.ndarray]]) -> None:
    """g2sr poses.txt layout; a frame without any pose gets a line of NaN (g2sr-make-bag skips and counts it)."""
    lines = [" ".join(f"{v:.9f}" for v in (T if T is not None else np.full((4, 4), np.nan)).reshape(-1)) for T in poses]
    write_text_atomically(path, "\n".join(lines) + "\n")


def check_outputs(a: argparse.Namespace) -> None:
    """Before the ~20-minute SfM: OUT and --json can be written, and OUT replaces nothing it should not
    (an existing file only with --overwrite; the folder's own poses, which OUT is refined from, never)."""
    check_result_file(a.out, "OUT")
    sources = {(a.folder / name).resolve() for name in ("poses.txt", "groundtruth.txt")}
    if a.json is not None:
        check_result_file(a.json, "--json", protect=[a.out, *sources, a.folder / "meta.json"], json_file=True)
    if a.workdir is not None:
        check_workdir(a.workdir)  # before the work too
    if a.out.resolve() in sources:
        raise ValueError(f"OUT {a.out} is the folder's own poses; write the refined poses elsewhere")
    if a.out.exists() and not a.overwrite:
        raise FileExistsError(f"OUT {a.out} exists; pass --overwrite to replace it")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="g2sr-refine-poses", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("folder", type=Path, help="posed RGB-D folder (g2sr or TUM layout)")
    p.add_argument("out", type=Path, help="refined colour-camera poses, g2sr poses.txt layout")
    p.add_argument("--layout", choices=("auto", "g2sr", "tum"), default="auto")
    p.add_argument("--intrinsics", type=_intrinsics_arg, default=None, metavar="FX,FY,CX,CY",
                   help="colour camera (default: the folder's intrinsics)")
    p.add_argument("--depth-extrinsic", type=_extrinsic_arg, default=None, metavar="TX,TY,TZ[,RX,RY,RZ]",
                   help="colour-from-depth transform: the folder's poses are the depth camera's (as in g2sr-make-bag)")
    p.add_argument("--overlap", type=int, default=10, help="sequential matching: each image against its next N (default 10)")
    p.add_argument("--refine-focal", action="store_true",
                   help="also refine the focal lengths (final global bundle adjustment; the principal point is kept): "
                        "the refined intrinsics are printed for g2sr-make-bag --intrinsics")
    p.add_argument("--workdir", type=Path, default=None, help="keep COLMAP's database and model here (default: a temporary folder)")
    p.add_argument("--json", type=Path, default=None, help="also write the summary as JSON")
    p.add_argument("--overwrite", action="store_true", help="replace an existing OUT (never the folder's own poses)")
    p.add_argument("--verbose", action="store_true", help="show COLMAP's progress log")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    tmp = None
    try:
        if not a.folder.is_dir():
            raise FileNotFoundError(f"{a.folder}: no such folder")
        if a.overlap < 1:
            raise ValueError(f"--overlap must be >= 1, got {a.overlap}")
        check_outputs(a)
        layout = detect_layout(a.folder) if a.layout == "auto" else a.layout
        src = load_tum(a.folder, a.intrinsics) if layout == "tum" else load_g2sr(a.folder)
        if a.intrinsics is not None:
            src.K = _K_from_values(*a.intrinsics)
        src.T_color_depth = a.depth_extrinsic
        workdir = a.workdir if a.workdir is not None else Path(tmp := tempfile.mkdtemp(prefix="g2sr-refine-"))
        result = refine_poses(src, workdir, a.overlap, a.refine_focal, a.verbose)
        write_poses(a.out, result.poses)
    except (FileNotFoundError, ValueError, RuntimeError, OSError) as err:
        print(f"g2sr-refine-poses: error: {err}", file=sys.stderr)
        return 2
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    summary = {
        "frames": len(result.poses), "registered": result.registered, "with_pose": sum(T is not None for T in result.poses),
        "scale": result.scale, "centre_shift_m": result.centre_shift_m, "rotation_shift_deg": result.rotation_shift_deg,
        "reprojection_px": result.reprojection_px,
        "intrinsics": [result.K[0, 0], result.K[1, 1], result.K[0, 2], result.K[1, 2]],
    }
    print(f"{layout} layout, {len(result.poses)} frames: {result.registered} registered by SfM, "
          f"{summary['with_pose']} with a pose written (SfM reprojection {result.reprojection_px:.2f} px)")
    print(f"  fitted to the source trajectory: scale {result.scale:.4f}; refined vs source (median): "
          f"centre {1e3 * result.centre_shift_m:.1f} mm, rotation {result.rotation_shift_deg:.2f} deg")
    print(f"  colour intrinsics: --intrinsics {','.join(f'{v:.2f}' for v in summary['intrinsics'])}")
    print(f"  written: {a.out}")
    if a.json is not None:
        write_text_atomically(a.json, json_text(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
