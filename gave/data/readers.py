"""Frame lists of the real on-disk RGB-D formats: ScanNet (SensReader export),
3DMatch RGB-D (and 7-Scenes in its layout) and TUM RGB-D. Each returns a list of
sequences, each a list of gave.data.io.Frame ordered by frame number."""

import glob
import os
import re

import numpy as np

from .io import DataError, Frame, check_rigid, read_intrinsics, read_pose, require_file

SCANNET_SPLIT_FILES = {"train": "scannetv2_train.txt", "valid": "scannetv2_val.txt", "test": "scannetv2_test.txt"}
TUM_DEPTH_SCALE = 5000.0
# Published calibration of the TUM RGB-D cameras (fx, fy, cx, cy), by sequence prefix.
TUM_INTRINSICS = {"freiburg1": (517.3, 516.5, 318.6, 255.3), "freiburg2": (520.9, 521.0, 325.1, 249.7),
                  "freiburg3": (535.4, 539.2, 320.1, 247.6)}
TUM_MAX_DT = 0.02  # seconds between associated colour and depth (the TUM tools' default)


def _numbered(paths, pattern):
    out = {}
    for p in paths:
        m = re.fullmatch(pattern, os.path.basename(p))
        if m:
            out[int(m.group(1))] = p
    return out


def scannet(root, split="train"):
    """<root>/scans/sceneXXXX_XX/{color/N.jpg, depth/N.png (mm), pose/N.txt,
    intrinsic/intrinsic_color.txt}; the split lists scene names, one per line, in
    <root>/scannetv2_{train,val,test}.txt (ScanNet's official files); split="all" takes
    every scene. Frames whose pose holds inf (lost tracking) are skipped."""
    scans = os.path.join(root, "scans")
    if not os.path.isdir(scans):
        raise DataError(f"ScanNet: missing folder {scans}")
    if split == "all":
        scenes = sorted(d for d in os.listdir(scans) if os.path.isdir(os.path.join(scans, d)))
    elif split in SCANNET_SPLIT_FILES:
        with open(require_file(os.path.join(root, SCANNET_SPLIT_FILES[split]))) as f:
            scenes = [line.strip() for line in f if line.strip()]
    else:
        raise ValueError(f"scannet: split must be one of {sorted(SCANNET_SPLIT_FILES) + ['all']}, got {split!r}")
    sequences = []
    for scene in scenes:
        d = os.path.join(scans, scene)
        if not os.path.isdir(d):
            raise DataError(f"ScanNet: scene {scene} of the {split} split is missing: {d}")
        K = read_intrinsics(os.path.join(d, "intrinsic", "intrinsic_color.txt"))
        colors = _numbered(glob.glob(os.path.join(d, "color", "*.jpg")), r"(\d+)\.jpg")
        frames = []
        for n in sorted(colors):
            depth = require_file(os.path.join(d, "depth", f"{n}.png"))
            pose = read_pose(os.path.join(d, "pose", f"{n}.txt"))
            if pose is None:
                continue  # ScanNet marks frames with lost tracking by an inf pose
            frames.append(Frame(colors[n], depth, pose, K, n, 1000.0, resize_color_to_depth=True))
        if not frames:
            raise DataError(f"ScanNet: scene {d} has no frames with a valid pose")
        sequences.append(frames)
    if not sequences:
        raise DataError(f"ScanNet: the {split} split of {root} lists no scenes")
    return sequences


def _threedmatch_sequence(folder, K):
    files = os.listdir(folder)
    colors = _numbered(files, r"frame-(\d+)\.color\.(?:png|jpg)")
    if not colors:
        raise DataError(f"3DMatch: no frame-NNNNNN.color.png/jpg in {folder}")
    frames = []
    for n in sorted(colors):
        stem = os.path.join(folder, f"frame-{n:06d}")
        pose = read_pose(require_file(stem + ".pose.txt"))
        if pose is None:
            raise DataError(f"{stem}.pose.txt: the pose is not finite")
        frames.append(Frame(os.path.join(folder, colors[n]), require_file(stem + ".depth.png"), pose, K, n))
    return frames


def threedmatch(root, scenes=None):
    """<root>/<scene>/seq-XX/frame-NNNNNN.{color.png|color.jpg, depth.png (mm), pose.txt}
    with <root>/<scene>/camera-intrinsics.txt. `root` may also be one scene or one
    sequence folder (frames directly in it, as ../shared/data/7scenes-redkitchen)."""
    if not os.path.isdir(root):
        raise DataError(f"3DMatch: missing folder {root}")

    def scene_sequences(scene_dir):
        intrinsics = os.path.join(scene_dir, "camera-intrinsics.txt")
        if not os.path.isfile(intrinsics):
            raise DataError(f"3DMatch: missing {intrinsics} (a scene folder holds its camera-intrinsics.txt "
                            f"beside its seq-* folders)")
        K = read_intrinsics(intrinsics)
        seqs = sorted(glob.glob(os.path.join(scene_dir, "seq-*")))
        if not seqs:  # frames straight in the scene folder
            return [_threedmatch_sequence(scene_dir, K)]
        return [_threedmatch_sequence(s, K) for s in seqs]

    if os.path.isfile(os.path.join(root, "camera-intrinsics.txt")):
        return scene_sequences(root)
    names = scenes or sorted(d for d in os.listdir(root) if os.path.isdir(os.path.join(root, d)))
    has_frames = any(re.fullmatch(r"frame-\d+\.color\.(?:png|jpg)", f) for f in os.listdir(root))
    if has_frames or (names and all(n.startswith("seq-") for n in names)):
        # root is a scene (or one sequence) without its intrinsics, not a folder of scenes
        raise DataError(f"3DMatch: missing {os.path.join(root, 'camera-intrinsics.txt')}: {root} holds "
                        f"{'frames' if has_frames else 'seq-* folders'}, so it is a scene, whose "
                        f"camera-intrinsics.txt belongs in it")
    if not names:
        raise DataError(f"3DMatch: no scene folders in {root}")
    return [seq for name in names for seq in scene_sequences(os.path.join(root, name))]


def _read_tum_list(path, columns, numeric=1, quaternion=None):
    """The rows of a TUM list file; the first `numeric` columns must be finite numbers, and
    the four from column `quaternion` (0-based), where given, a non-zero quaternion."""
    rows = []
    with open(require_file(path), encoding="utf-8") as f:
        try:
            lines = f.readlines()
        except UnicodeDecodeError as e:
            raise DataError(f"{path}: not UTF-8 text (byte {e.start}: {e.reason})") from None
        for k, line in enumerate(lines, 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            parts = line.split()
            if len(parts) != columns:
                raise DataError(f"{path}, line {k}: expected {columns} columns, got {len(parts)}")
            for c, token in enumerate(parts[:numeric]):
                try:
                    ok = np.isfinite(float(token))
                except ValueError:
                    ok = False
                if not ok:
                    raise DataError(f"{path}, line {k}, column {c + 1}: expected a finite number, got {token!r}")
            if quaternion is not None and not np.linalg.norm([float(v) for v in parts[quaternion:quaternion + 4]]) > 0:
                raise DataError(f"{path}, line {k}: the quaternion (qx qy qz qw) is zero, not a rotation")
            rows.append(parts)
    if not rows:
        raise DataError(f"{path}: no entries")
    return rows


def quaternion_matrix(q):
    """Rotation of a unit quaternion (qx, qy, qz, qw)."""
    x, y, z, w = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _slerp(q0, q1, a):
    q0, q1 = q0 / np.linalg.norm(q0), q1 / np.linalg.norm(q1)
    if np.dot(q0, q1) < 0:
        q1 = -q1
    th = 2 * np.arctan2(np.linalg.norm(q1 - q0), np.linalg.norm(q1 + q0))  # exact also for tiny angles
    if th < 1e-12:
        return q0
    q = (np.sin((1 - a) * th) * q0 + np.sin(a * th) * q1) / np.sin(th)
    return q / np.linalg.norm(q)


def associate(first, second, max_dt=TUM_MAX_DT):
    """(i, j) index pairs of two timestamp arrays, as the TUM tools' associate.py makes
    them whatever the order of either: of all pairs less than max_dt seconds apart, the
    closest first, each timestamp used once; sorted by first[i]."""
    order = np.argsort(second, kind="stable")
    ordered = np.asarray(second)[order]
    candidates = []
    for i, t in enumerate(first):
        lo, hi = np.searchsorted(ordered, [t - max_dt, t + max_dt])
        near = range(max(lo - 1, 0), min(hi + 1, len(ordered)))
        candidates += [(abs(t - ordered[k]), i, int(order[k])) for k in near if abs(t - ordered[k]) < max_dt]
    candidates.sort()
    used_first, used_second, pairs = set(), set(), []
    for _, i, j in candidates:
        if i not in used_first and j not in used_second:
            used_first.add(i)
            used_second.add(j)
            pairs.append((i, j))
    return sorted(pairs, key=lambda p: (first[p[0]], p[0]))


def tum(root, K=None):
    """One TUM RGB-D sequence folder: rgb.txt, depth.txt, groundtruth.txt (timestamp tx
    ty tz qx qy qz qw, camera-to-world), their lines in any order. Depth and colour frames
    are associated by timestamp as the TUM tools do (associate: nearest first, less than 20
    ms apart, each frame once; a depth frame without a colour frame is dropped); each
    takes the pose interpolated at its depth timestamp (depth frames outside the ground
    truth's time span are dropped). Depth scale 5000. K: given (3x3), or the published
    calibration of the freiburg1/2/3 camera named in the folder name. Frame numbers are the
    depth frames' positions in time order (pairs are `spacing` depth frames apart in time)."""
    if K is None:
        name = os.path.basename(os.path.normpath(root))
        cam = next((v for k, v in TUM_INTRINSICS.items() if k in name), None)
        if cam is None:
            raise DataError(f"TUM: cannot tell the camera from the folder name {name!r} (none of "
                            f"{sorted(TUM_INTRINSICS)}); pass its intrinsics, --intrinsics fx,fy,cx,cy")
        fx, fy, cx, cy = cam
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    K = np.asarray(K, dtype=np.float64)
    rgb = _read_tum_list(os.path.join(root, "rgb.txt"), 2)
    depth = _read_tum_list(os.path.join(root, "depth.txt"), 2)
    gt = np.array(_read_tum_list(os.path.join(root, "groundtruth.txt"), 8, numeric=8, quaternion=4), dtype=np.float64)
    gt = gt[np.argsort(gt[:, 0])]
    depth_t = np.array([float(d[0]) for d in depth])
    position = np.argsort(np.argsort(depth_t, kind="stable"), kind="stable")  # in time order, of all depth frames
    frames = []
    for i, k in associate(depth_t, np.array([float(r[0]) for r in rgb])):
        t, dpath, n = depth_t[i], depth[i][1], int(position[i])
        if not gt[0, 0] <= t <= gt[-1, 0]:
            continue
        j = min(max(int(np.searchsorted(gt[:, 0], t)), 1), len(gt) - 1)
        a = 0.0 if gt[j, 0] == gt[j - 1, 0] else (t - gt[j - 1, 0]) / (gt[j, 0] - gt[j - 1, 0])
        pose = np.eye(4)
        pose[:3, :3] = quaternion_matrix(_slerp(gt[j - 1, 4:], gt[j, 4:], a))
        pose[:3, 3] = (1 - a) * gt[j - 1, 1:4] + a * gt[j, 1:4]
        check_rigid(pose, os.path.join(root, "groundtruth.txt"))
        frames.append(Frame(require_file(os.path.join(root, rgb[k][1])), require_file(os.path.join(root, dpath)),
                            pose, K, n, TUM_DEPTH_SCALE))
    if not frames:
        raise DataError(f"TUM: no depth frame of {root} has a colour frame within {TUM_MAX_DT} s and a pose")
    return [frames]
