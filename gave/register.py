"""Register your own RGB-D frames: python -m gave.register pair | sequence

  pair      RGB0 DEPTH0 RGB1 DEPTH1 --intrinsics fx,fy,cx,cy: the 4x4 pose that maps frame 0's
            points into frame 1's camera
  sequence  DIR (TUM RGB-D or the 3DMatch layout) --out FOLDER: frame-to-frame registration chained
            into a trajectory (trajectory.txt in the TUM format), its ATE and RPE against the
            ground truth (metrics.json), trajectory.png and the fused cloud.ply

Methods (METHODS): gave (the committed GAVE's correspondences and the randomized weighted
Procrustes, gave.evaluate's ModelMethod), gave+icp (refined by gave.open3d_baselines'
point-to-plane ICP), sift (SIFT + RANSAC), o3d-fpfh+icp and o3d-odometry (Open3D). --refine
icp (refine="icp") refines any method's pose by that ICP (gave.refinement): gave so refined
is gave+icp, sift so refined sift+icp; a method already "+icp" is refined once. Every
method sees the pair as gave.evaluate does: resized so that the shorter side is `size`
(128, the committed model's) and centre-cropped to a square, so that a pose here equals
gave.evaluate's for the same pair, model and seed.

The default method, gave+icp (the ICP needs open3d, the baselines extra), is the one measured
best on the real sequences in ../shared/data (python -m gave.register sequence, every method,
128x128, a 2-core AMD EPYC; results/register-*/): RPE of consecutive frames (rotation RMSE,
translation RMSE) and ATE RMSE. RealSense tabletop, 25 frames (every 2nd file): gave+icp 0.72
degrees, 0.40 cm, ATE 0.89 cm; o3d-fpfh+icp 0.74, 0.42, 0.85; gave 1.80, 1.07, 6.28; sift 2.99,
1.72, 2.76; o3d-odometry diverges (80 degrees). TUM fr3 cabinet, 58 keyframes: gave+icp 2.07
degrees, 4.53 cm, ATE 7.9 cm; o3d-fpfh+icp 2.46, 6.45, 19.5 (its RANSAC runs on several
threads: 2.40, 6.29, 19.6 in another run); gave 4.76, 10.0, 71.0; sift 44.7, 84.3, 142;
o3d-odometry 28.0, 62.4, 211. Without open3d, choose gave (or sift).

The default checkpoint (DEFAULT_CHECKPOINT, package data in gave/weights/) is the committed
GAVE trained at 128x128 on the first 70% of 7-Scenes RedKitchen (a byte copy of
results/comparison-gpu-128px/gave_7scenes_seed0_fp16.pt: seed 0, float16, 6.4 MB). Measured
against the other committed one (results/comparison-cpu-64px, trained at 64x64) on the 45
shared RealSense tabletop pairs 10 frames apart (gave.evaluate, boosted alignment, a 2-core
AMD EPYC): mean rotation / translation error 3.5 degrees / 2.1 cm against 3.8 / 2.4 at
128x128, and 3.1 / 1.9 against 3.6 / 2.3 at 64x64.
"""

import argparse
import dataclasses
import json
import os
import re
import sys
import time
from importlib import resources
from typing import Optional

import numpy as np
import torch

from . import evaluate, open3d_baselines, refinement, trajectory
from .checkpoint import load_model, pick_device
from .cloud import Fusion, write_ply
from .config import ConfigError, device_flag, parse_intrinsics, whole_number
from .data import readers
from .data.io import DataError, Frame, pinhole_problem, read_color, read_depth, read_intrinsics
from .data.pairs import resize_crop
from .errors import UserError, add_debug_flag, reported
from .run_folder import owned, require_writable
from .sift import INLIER_M

METHODS = ("gave", "gave+icp", "sift", "o3d-fpfh+icp", "o3d-odometry")
DEFAULT_METHOD = "gave+icp"  # measured best: the module docstring
DEFAULT_SIZE = 128
DEFAULT_CHECKPOINT = "gave_7scenes_128px_fp16.pt"  # in gave/weights/
# A scene whose median depth lies outside this range is a wrong depth scale, not a scene.
NEAREST_M, FARTHEST_M = 0.05, 20.0
CLOUD_VOXEL_M = 0.01
# The share of frame 0's points within this distance of frame 1's after the pose: Open3D's "fitness".
FITNESS_M = open3d_baselines.ICP_DISTANCE


class InputError(UserError, ValueError):
    """A frame, depth map or intrinsics that cannot be registered; the message names it."""


class OptionError(InputError):
    """An input the user chose on the command line (intrinsics, depth scale): exit 2 there;
    `option` names it."""

    option = None


class IntrinsicsError(OptionError):
    option = "--intrinsics"


class DepthScaleError(OptionError):
    option = "--depth-scale"


def default_checkpoint():
    """The path of the GAVE checkpoint shipped inside the package."""
    return str(resources.files("gave") / "weights" / DEFAULT_CHECKPOINT)


@dataclasses.dataclass
class PairResult:
    """What a registration measured besides the pose: inliers (matches within 5 cm under the
    pose, for the methods that match: gave, sift, either refined) out of matches, fitness (the
    share of frame 0's points with a frame-1 point within 5 cm after the pose, every method)
    and the seconds it took."""

    method: str
    inliers: Optional[int] = None
    matches: Optional[int] = None
    fitness: Optional[float] = None
    seconds: float = 0.0


def _depth_metres(depth, depth_scale, name):
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise InputError(f"{name}: expected a depth map (H, W), got shape {depth.shape}")
    if np.issubdtype(depth.dtype, np.integer):
        if not (np.isfinite(depth_scale) and depth_scale > 0):
            raise DepthScaleError(f"depth scale: expected a positive number of units per metre, got {depth_scale!r}")
        metres = depth.astype(np.float32) / np.float32(depth_scale)
    elif np.issubdtype(depth.dtype, np.floating):
        metres = np.where(np.isfinite(depth), depth, 0).astype(np.float32)  # NaN / inf: no measurement
        depth_scale = None
    else:
        raise InputError(f"{name}: expected integer depth (with a depth scale) or float metres, got {depth.dtype}")
    if (metres < 0).any():
        raise InputError(f"{name}: negative depth ({float(metres.min()):g} m); 0 marks a missing measurement")
    valid = metres > 0
    if not valid.any():
        raise InputError(f"{name}: no valid depth (every pixel is 0)")
    median = float(np.median(metres[valid]))
    if not NEAREST_M <= median <= FARTHEST_M:
        where = (f"with depth scale {depth_scale:g} units per metre" if depth_scale else "as float metres")
        raise DepthScaleError(f"{name}: {where} the scene's median depth is {median:.4g} m, outside "
                              f"{NEAREST_M:g}-{FARTHEST_M:g} m: check the depth scale (1000 for Kinect/RealSense "
                              f"PNGs in millimetres, 5000 for TUM)")
    return metres


def _colour_uint8(rgb, name):
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise InputError(f"{name}: expected colour (H, W, 3), got shape {rgb.shape}")
    if rgb.dtype == np.uint8:
        return rgb
    if np.issubdtype(rgb.dtype, np.floating) and np.isfinite(rgb).all() and rgb.min() >= 0 and rgb.max() <= 1:
        return (rgb * 255).round().astype(np.uint8)
    raise InputError(f"{name}: expected uint8 colour or float in [0, 1], got {rgb.dtype} "
                     f"in [{float(np.nanmin(rgb)):g}, {float(np.nanmax(rgb)):g}]")


def check_intrinsics(K, H, W, name="K"):
    """K as float64 (3, 3), or an OptionError: a pinhole matrix whose principal point lies in
    the (H, W) image."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise IntrinsicsError(f"{name}: expected a finite 3x3 matrix, got shape {K.shape}")
    problem = pinhole_problem(K)
    if problem:
        raise IntrinsicsError(f"{name}: {problem}")
    if not (0 < K[0, 2] < W and 0 < K[1, 2] < H):
        raise IntrinsicsError(f"{name}: principal point ({K[0, 2]:g}, {K[1, 2]:g}) lies outside the {W}x{H} image")
    return K


def prepare_frame(rgb, depth, K, depth_scale, size, names=("rgb", "depth")):
    """(rgb (3, S, S) in [-1, 1], depth (1, S, S) metres, K (3, 3)) as gave.data's load_frame
    makes them (the same bits for the same files), after checking the inputs."""
    rgb = _colour_uint8(rgb, names[0])
    metres = _depth_metres(depth, depth_scale, names[1])
    if rgb.shape[:2] != metres.shape:
        raise InputError(f"{names[0]} is {rgb.shape[1]}x{rgb.shape[0]} but {names[1]} is "
                         f"{metres.shape[1]}x{metres.shape[0]}: colour and depth must have the same size")
    K = check_intrinsics(K, *metres.shape)
    rgb, metres, K = resize_crop(rgb, metres, K, size)
    if not (metres > 0).any():
        raise InputError(f"{names[1]}: no valid depth in the centre {size}x{size} crop")
    rgb = torch.tensor(rgb, dtype=torch.float32).permute(2, 0, 1) / 127.5 - 1
    return rgb, torch.tensor(metres, dtype=torch.float32)[None], K


def _fitness(p0, p1, Rt):
    from scipy.spatial import cKDTree

    moved = p0 @ Rt[:3, :3].T + Rt[:3, 3]
    # every core: on one, this query took 12 of a card's 31 ms a pair
    dist = cKDTree(p1).query(moved, distance_upper_bound=FITNESS_M, workers=-1)[0]
    return float(np.mean(dist < FITNESS_M))


class Registrar:
    """Registers pairs with one method, refined by `refine` (gave.refinement: "icp" on top of
    any method; a method named "+icp" is its method refined so); loads the model once (the
    GAVE methods). `method` is then the name of what it registers with (gave with refine
    icp: gave+icp), `base` the method it refines and `refine` the refinement. The
    randomized parts are seeded by seed and the pair's index (as gave.evaluate seeds a run
    of batch size 1), so that the same call gives the same pose. The GAVE methods encode
    each distinct frame once (gave.evaluate.ViewFeatures), so registering a sequence frame
    to frame costs one encoding a pair."""

    def __init__(self, method=DEFAULT_METHOD, checkpoint=None, device=None, size=DEFAULT_SIZE, seed=0,
                 backend="auto", refine="none"):
        if method not in METHODS:
            raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
        if size < 16 or size % 8:
            raise ValueError(f"size: expected a multiple of 8 of at least 16, got {size!r}")
        self.base, self.refine = refinement.combine(method, refine)
        self.method, self.size, self.seed = refinement.join(self.base, self.refine), size, seed
        self.device = pick_device("auto" if device is None else str(device))
        if method.startswith("o3d") or refinement.split(method)[1] != "none":
            try:
                open3d_baselines.require()
            except ImportError as e:
                raise ImportError(f"method {method}: {e}; or choose a method without Open3D: gave or sift") from None
        refinement.require(self.refine)  # refine= on a method that needs no Open3D itself
        self.checkpoint = None
        if self.base == "gave":
            self.checkpoint = checkpoint or default_checkpoint()
            self._method = evaluate.ModelMethod(load_model(self.checkpoint, backend).to(self.device), "boost", seed)
        elif self.base == "sift":
            self._method = evaluate.sift_method(seed)
        else:  # unrefined: register_prepared refines every method's pose alike
            self._method = evaluate.open3d_method(self.base, seed)

    def register(self, rgb0, depth0, rgb1, depth1, K, depth_scale=1000.0, index=0):
        """(pose (4, 4) float64 mapping frame 0's points into frame 1's camera, PairResult)
        of one pair: colour uint8 (H, W, 3) or float in [0, 1], depth integer in depth_scale
        units per metre or float metres (0, NaN: no measurement), K (3, 3) of the frames'
        own resolution, pixel centres at +0.5 (gave.geometry), as the readers take
        camera-intrinsics.txt."""
        shapes = [np.shape(a)[:2] for a in (rgb0, depth0, rgb1, depth1)]
        if len(set(shapes)) > 1:
            raise InputError("frames of different sizes (H, W): rgb0 {}, depth0 {}, rgb1 {}, depth1 {}".format(*shapes))
        return self.register_prepared(prepare_frame(rgb0, depth0, K, depth_scale, self.size, ("rgb0", "depth0")),
                                      prepare_frame(rgb1, depth1, K, depth_scale, self.size, ("rgb1", "depth1")),
                                      index)

    def register_prepared(self, view0, view1, index=0, gave=None):
        """register() of two prepare_frame() results. gave: for a refined method (gave+icp),
        the (pose, PairResult) of its method unrefined (gave) on this pair (same checkpoint,
        size, seed and index), refined instead of computed again (a sequence run with both
        methods); its seconds count in the result's."""
        start = time.perf_counter()
        (r0, d0, K), (r1, d1, _) = view0, view1
        if gave is not None and self.refine != "none":
            Rt, matched, before = gave[0][:3], gave[1].matched, gave[1].seconds
        else:
            b = {"rgb0": r0[None], "depth0": d0[None], "rgb1": r1[None], "depth1": d1[None],
                 "K": torch.tensor(K, dtype=torch.float32)[None], "Rt": torch.eye(3, 4)[None]}
            b = {k: v.to(self.device) for k, v in b.items()}
            Rt, matches = self._method(b, index)
            Rt, before = Rt[0].detach().cpu().double().numpy(), 0.0
            matched = None if matches is None else [m.detach().cpu().double().numpy() for m in matches[0][:2]]
        p0, p1 = open3d_baselines.points(d0, K), open3d_baselines.points(d1, K)
        Rt = refinement.refine_pose(self.refine, p0, p1, Rt)
        result = PairResult(self.method)
        result.matched = matched  # (frame 0's, frame 1's matched points); not a field: not in the JSON
        if matched is not None:
            m0, m1 = matched
            result.matches = len(m0)
            result.inliers = int((np.linalg.norm(m0 @ Rt[:3, :3].T + Rt[:3, 3] - m1, axis=1) < INLIER_M).sum())
        result.fitness = _fitness(p0, p1, Rt)
        pose = np.eye(4)
        pose[:3] = Rt
        result.seconds = before + time.perf_counter() - start
        return pose, result


def register_pair(rgb0, depth0, rgb1, depth1, K, method=DEFAULT_METHOD, checkpoint=None, device=None,
                  depth_scale=1000.0, size=DEFAULT_SIZE, seed=0, refine="none"):
    """The 4x4 float64 pose that maps frame 0's points into frame 1's camera and a
    PairResult, by `method` (METHODS; the default and the checkpoint: see the module's
    docstring) refined by `refine` ("icp" or "none", Registrar's). Inputs as
    Registrar.register takes them; a Registrar registers many pairs with the model loaded
    once."""
    return Registrar(method, checkpoint, device, size, seed, refine=refine).register(rgb0, depth0, rgb1, depth1, K,
                                                                                   depth_scale)


# --- sequences

def _frames_without_poses(folder):
    """A 3DMatch-layout folder without pose files: its frames, poses None."""
    K = read_intrinsics(os.path.join(folder, "camera-intrinsics.txt"))
    frames = []
    for name in os.listdir(folder):
        m = re.fullmatch(r"frame-(\d+)\.color\.(?:png|jpg)", name)
        if m:
            stem = os.path.join(folder, f"frame-{m.group(1)}")
            frames.append(Frame(os.path.join(folder, name), stem + ".depth.png", None, K, int(m.group(1))))
    return sorted(frames, key=lambda f: f.number)


def sequence_frames(folder, dataset="auto"):
    """(frames, timestamps) of one sequence folder: TUM RGB-D (rgb.txt, depth.txt,
    groundtruth.txt; timestamps the depth frames') or the 3DMatch layout (timestamps the
    frame numbers; pose files optional)."""
    if not os.path.isdir(folder):
        raise DataError(f"{folder}: no such folder")
    if dataset == "auto":
        dataset = "tum" if os.path.isfile(os.path.join(folder, "rgb.txt")) else "3dmatch"
    if dataset == "tum":
        frames = readers.tum(folder)[0]
        stamps = [float(row[0]) for row in readers._read_tum_list(os.path.join(folder, "depth.txt"), 2)]
        return frames, [stamps[f.number] for f in frames]
    has_poses = any(n.endswith(".pose.txt") for n in os.listdir(folder))
    if has_poses or not os.path.isfile(os.path.join(folder, "camera-intrinsics.txt")):
        seqs = readers.threedmatch(folder)
        if len(seqs) != 1:
            raise DataError(f"{folder}: {len(seqs)} sequences; name one of them (a seq-* folder)")
        frames = seqs[0]
    else:
        frames = _frames_without_poses(folder)
    return frames, [float(f.number) for f in frames]


def _read_frame(frame, depth_scale):
    rgb = read_color(frame.color)
    raw = read_depth(frame.depth, 1.0)  # the stored units, as float32 (exact for 16-bit)
    return rgb, raw.astype(np.int64), frame.depth_scale if depth_scale is None else depth_scale


def register_sequence(frames, registrar, depth_scale=None, progress=True, fusion=None, gave=None):
    """Relative poses of each frame to the one before it in `frames` (N - 1, 4, 4), and the
    PairResults; fusion (a gave.cloud.Fusion), where given, gets every frame at its own
    resolution along the chained trajectory. gave: for a refined registrar (gave+icp), its
    unrefined method's (gave's) (relative poses, results) on these frames, which it refines
    (Registrar.register_prepared)."""
    from tqdm import tqdm

    if len(frames) < 2:
        raise DataError(f"a sequence needs at least two frames to register, got {len(frames)}")
    relative, results = [], []
    bar = tqdm(total=len(frames) - 1, unit="pairs", desc=registrar.method, disable=not progress, file=sys.stderr)
    previous, pose = None, np.eye(4)
    for k, frame in enumerate(frames):
        rgb, raw, scale = _read_frame(frame, depth_scale)
        try:
            view = prepare_frame(rgb, raw, frame.K, scale, registrar.size, (frame.color, frame.depth))
        except OptionError as e:  # the folder's own intrinsics or depth scale
            raise DataError(f"{frame.color}: {e}") from None
        if previous is not None:
            if view[1].shape != previous[1].shape or raw.shape != previous_shape:
                raise DataError(f"frames of different sizes: {frame.depth} is {raw.shape[1]}x{raw.shape[0]}, the "
                                f"frame before it {previous_shape[1]}x{previous_shape[0]}")
            rel, result = registrar.register_prepared(previous, view, k - 1,
                                                      None if gave is None else (gave[0][k - 1], gave[1][k - 1]))
            relative.append(rel)
            results.append(result)
            pose = pose @ np.linalg.inv(rel)
            bar.update(1)
        if fusion is not None:
            fusion.add(rgb, raw.astype(np.float32) / np.float32(scale), frame.K, pose)
        previous, previous_shape = view, raw.shape
    bar.close()
    return np.stack(relative), results


def sequence_metrics(estimate, truth, results, seconds):
    """metrics.json's entry of one method: ATE and RPE (consecutive frames) where there is
    a truth, and the speed."""
    out = {"pairs": len(results), "seconds": seconds, "pairs_per_s": len(results) / seconds if seconds else None,
           "mean_fitness": float(np.mean([r.fitness for r in results]))}
    if truth is not None:
        out["ate"] = trajectory.ate(estimate, truth)[0]
        out["rpe"] = trajectory.rpe(estimate, truth, 1)[0]
    return out


def table(metrics):
    """The side-by-side Markdown table of metrics.json's methods."""
    head = "| method | ATE RMSE cm | ATE median cm | RPE trans. RMSE cm | RPE rot. RMSE ° | RPE rot. median ° | pairs/s |"
    lines = [head, "|---|---|---|---|---|---|---|"]
    for name, m in metrics.items():
        if "ate" in m:
            a, r = m["ate"], m["rpe"]
            cells = [f"{a['rmse'] * 100:.2f}", f"{a['median'] * 100:.2f}", f"{r['translation_rmse'] * 100:.2f}",
                     f"{r['rotation_rmse']:.2f}", f"{r['rotation_median']:.2f}"]
        else:
            cells = ["-"] * 5
        lines.append("| " + " | ".join([name] + cells + [f"{m['pairs_per_s']:.2f}"]) + " |")
    return "\n".join(lines)


def _write_json(path, obj):
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=2)
    os.replace(tmp, path)


def refined_names(methods, refine):
    """The name of each method (METHODS) refined by `refine` (Registrar.method: gave with icp
    is gave+icp); a ValueError where two methods would then be one."""
    names = [refinement.join(*refinement.combine(m, refine)) for m in methods]
    for name in names:
        same = [m for m, n in zip(methods, names) if n == name]
        if len(same) > 1:
            raise ValueError(f"{' and '.join(same)} refined by {refine} are one method, {name}: give one of them")
    return names


def run_sequence(folder, methods, out, dataset="auto", spacing=1, checkpoint=None, device=None, size=DEFAULT_SIZE,
                 seed=0, depth_scale=None, voxel=CLOUD_VOXEL_M, progress=True, refine="none"):
    """Every method along the sequence (every `spacing`-th frame, each to the one before),
    refined by `refine` (named as refined_names says), its files in `out` (trajectory.txt,
    cloud.ply: in out/<method>/ where there are several methods; metrics.json, metrics.md
    and trajectory.png in out); returns metrics.json's dict."""
    frames, stamps = sequence_frames(folder, dataset)
    frames, stamps = frames[::spacing], stamps[::spacing]
    if len(frames) < 2:
        raise DataError(f"{folder}: {len(frames)} frame(s) at spacing {spacing}: a sequence needs at least two")
    truth = np.stack([f.pose for f in frames]) if all(f.pose is not None for f in frames) else None
    if truth is not None:
        truth = np.linalg.inv(truth[0]) @ truth  # the first camera is the world, as in the estimate
    names = dict(zip(methods, refined_names(methods, refine)))
    methods = list(names.values())
    metrics, estimates, runs = {}, {}, {}
    # The unrefined first: a refined method refines the poses of its method where that ran too (gave, gave+icp).
    for given in sorted(names, key=lambda m: refinement.split(names[m])[1] != "none"):
        registrar = Registrar(given, checkpoint, device, size, seed, refine=refine)
        method = registrar.method
        where = out if len(methods) == 1 else os.path.join(out, method)
        os.makedirs(where, exist_ok=True)
        fusion = Fusion(voxel)
        start = time.perf_counter()
        unrefined = runs.get(registrar.base) if registrar.refine != "none" else None
        relative, results = runs[method] = register_sequence(frames, registrar, depth_scale, progress, fusion,
                                                             unrefined)
        seconds = sum(r.seconds for r in results)
        estimates[method] = trajectory.chain(relative)
        trajectory.write_tum(os.path.join(where, "trajectory.txt"), stamps, estimates[method])
        write_ply(os.path.join(where, "cloud.ply"), *fusion.result())
        metrics[method] = sequence_metrics(estimates[method], truth, results, seconds)
        metrics[method]["wall_s"] = time.perf_counter() - start
    info = {"folder": folder, "frames": len(frames), "spacing": spacing, "size": size, "seed": seed,
            "checkpoint": checkpoint or (DEFAULT_CHECKPOINT if any(m.startswith("gave") for m in methods) else None),
            "ground_truth": truth is not None, "methods": {m: metrics[m] for m in methods}}
    _write_json(os.path.join(out, "metrics.json"), info)
    md = table(info["methods"])
    with open(os.path.join(out, "metrics.md"), "w", encoding="utf-8") as f:
        f.write(md + "\n")
    trajectory.plot(os.path.join(out, "trajectory.png"), {m: estimates[m] for m in methods}, truth,
                    f"{os.path.basename(os.path.normpath(folder))}: {len(frames)} frames, spacing {spacing}, "
                    f"{size}x{size}")
    return info, md


# --- the command line

def _parser():
    p = argparse.ArgumentParser(prog="python -m gave.register", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--checkpoint", default=None, help="a gave.train checkpoint or a released GAVE .pkl "
                                                           "(default: the GAVE shipped in the package)")
    common.add_argument("--size", type=whole_number(16), default=DEFAULT_SIZE,
                        help="the square the frames are resized and cropped to (a multiple of 8)")
    common.add_argument("--device", type=device_flag, default="auto", help="auto | cpu | cuda | cuda:N")
    common.add_argument("--seed", type=whole_number(0), default=0)
    common.add_argument("--overwrite", action="store_true", help="write over the files of an existing --out")
    refinement.add_flag(common)
    add_debug_flag(common)
    pair = sub.add_parser("pair", parents=[common], help="the pose between two RGB-D frames")
    for name in ("rgb0", "depth0", "rgb1", "depth1"):
        pair.add_argument(name, help="colour image (PNG/JPEG)" if name.startswith("rgb") else "16-bit depth PNG")
    pair.add_argument("--intrinsics", required=True, help="fx,fy,cx,cy in pixels of the frames' own resolution")
    pair.add_argument("--depth-scale", type=float, default=1000.0,
                      help="depth units per metre (1000: Kinect/RealSense millimetres, 5000: TUM)")
    pair.add_argument("--method", choices=METHODS, default=DEFAULT_METHOD)
    pair.add_argument("--out", default=None, help="also write the pose and its result to this JSON file")
    seq = sub.add_parser("sequence", parents=[common], help="a trajectory, its errors, a picture and a cloud")
    seq.add_argument("dir", help="a TUM RGB-D sequence folder or a 3DMatch-layout one (camera-intrinsics.txt)")
    seq.add_argument("--dataset", choices=("auto", "tum", "3dmatch"), default="auto")
    seq.add_argument("--spacing", type=whole_number(1), default=1,
                     help="every Nth frame, each registered to the one N frames before it")
    group = seq.add_mutually_exclusive_group()
    group.add_argument("--method", choices=METHODS, default=None)
    group.add_argument("--methods", default=None, help=f"comma-separated, side by side, from {', '.join(METHODS)}")
    seq.add_argument("--depth-scale", type=float, default=None,
                     help="depth units per metre (default: the format's, 1000 for 3DMatch, 5000 for TUM)")
    seq.add_argument("--voxel", type=float, default=CLOUD_VOXEL_M, help="cloud.ply's voxel edge in metres")
    seq.add_argument("--out", required=True, help="the run's folder (not written over unless --overwrite)")
    seq.add_argument("--quiet", action="store_true", help="no progress bar")
    return p, {"pair": pair, "sequence": seq}


def _check_out(out, overwrite):
    """An existing --out (a file, or a folder with anything in it) is written over only when asked."""
    taken = os.path.lexists(out) and not (os.path.isdir(out) and not os.listdir(out))
    if taken and not overwrite:
        raise FileExistsError(f"--out {out} exists: choose another, or pass --overwrite to write over its files")


def _positive(parser, flag, value):
    if value is not None and not (np.isfinite(value) and value > 0):
        parser.error(f"{flag}: expected a positive number, got {value}")


def _pair(args, parser):
    try:
        fx, fy, cx, cy = parse_intrinsics(args.intrinsics)
    except ValueError as e:
        parser.error(f"--intrinsics: {e}")
    try:
        refinement.require(args.refine)  # before the frames are read and --out checked
    except ImportError as e:
        parser.error(f"--{e}")
    _positive(parser, "--depth-scale", args.depth_scale)
    if args.out:
        _check_out(args.out, args.overwrite)
        require_writable(os.path.dirname(os.path.abspath(args.out)))
    rgb0, rgb1 = read_color(args.rgb0), read_color(args.rgb1)
    d0, d1 = (read_depth(p, 1.0).astype(np.int64) for p in (args.depth0, args.depth1))  # the stored units
    images = ((args.rgb0, rgb0), (args.depth0, d0), (args.rgb1, rgb1), (args.depth1, d1))
    if len({a.shape[:2] for _, a in images}) > 1:
        raise DataError("frames of different sizes: " + ", ".join(f"{p} {a.shape[1]}x{a.shape[0]}" for p, a in images))
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    try:
        views = [prepare_frame(rgb, d, K, args.depth_scale, args.size, names)
                 for rgb, d, names in ((rgb0, d0, (args.rgb0, args.depth0)), (rgb1, d1, (args.rgb1, args.depth1)))]
    except OptionError as e:
        parser.error(f"{e.option}: {e}")
    try:
        registrar = Registrar(args.method, args.checkpoint, args.device, args.size, args.seed, refine=args.refine)
    except ImportError as e:  # "method ...: " or "refine ...: " and what to install
        parser.error(f"--{e}")
    pose, result = registrar.register_prepared(*views)
    with np.printoptions(precision=6, suppress=True):
        print(pose)
    print(f"{result.method}: {result.seconds:.2f} s, fitness {result.fitness:.3f}"
          + (f", {result.inliers} of {result.matches} matches within {INLIER_M * 100:g} cm"
             if result.matches is not None else ""), file=sys.stderr)
    if args.out:
        _write_json(args.out, {"pose": pose.tolist(), **dataclasses.asdict(result),
                               "checkpoint": registrar.checkpoint, "size": args.size, "seed": args.seed})
        print(f"wrote {args.out}", file=sys.stderr)
    return pose


def _sequence(args, parser):
    methods = args.methods.split(",") if args.methods else [args.method or DEFAULT_METHOD]
    if any(m not in METHODS for m in methods) or len(set(methods)) != len(methods):
        parser.error(f"--methods: expected distinct names from {', '.join(METHODS)}, got {args.methods!r}")
    try:
        refined_names(methods, args.refine)
    except ValueError as e:
        parser.error(f"--refine {args.refine}: --methods: {e}")
    _positive(parser, "--depth-scale", args.depth_scale)
    _positive(parser, "--voxel", args.voxel)
    if any(m.startswith("o3d") or refinement.split(m)[1] != "none" for m in methods):
        try:
            open3d_baselines.require()
        except ImportError as e:
            parser.error(f"--methods: {e}")
    try:
        refinement.require(args.refine)
    except ImportError as e:
        parser.error(f"--{e}")
    _check_out(args.out, args.overwrite)
    sequence_frames(args.dir, args.dataset)  # the folder's errors before the run folder exists
    with owned(args.out):
        require_writable(args.out)
        info, md = run_sequence(args.dir, methods, args.out, args.dataset, args.spacing, args.checkpoint,
                                args.device, args.size, args.seed, args.depth_scale, args.voxel, not args.quiet,
                                args.refine)
    evaluate.print_text(md)
    print(f"wrote {args.out}: metrics.json, metrics.md, trajectory.png, trajectory.txt and cloud.ply"
          + (" per method" if len(methods) > 1 else ""), file=sys.stderr)
    return info


def run(argv=None):
    """The command line's work: the pose (pair) or metrics.json's dict (sequence)."""
    parser, subs = _parser()
    args = parser.parse_args(argv)
    try:
        return (_pair if args.command == "pair" else _sequence)(args, subs[args.command])
    except ConfigError as e:  # --device naming a device that is not here
        subs[args.command].error(str(e))


@reported("python -m gave.register")
def main(argv=None):
    run(argv)


if __name__ == "__main__":
    main()
