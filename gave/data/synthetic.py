"""An embedded synthetic RGB-D dataset: procedurally generated textured rooms with
furniture-like boxes and wall posters, ray-cast to RGB-D pairs with a known camera
motion of the size of real 20-frame gaps (5-15 degrees, 10-30 cm), with Kinect-like
depth noise and holes. Nothing to download; deterministic for a seed.

Geometry: a room (an axis-aligned box seen from inside) and oriented boxes (yaw only)
standing on the floor, on each other or flat on the walls. World frame z up; cameras
x right, y down, z forward; poses are camera-to-world. Shading is Lambertian (view
independent, as the photometric loss assumes) from point lights plus ambient light.

The ray casting and shading run on the dataset's device (SyntheticPairs(device=...)); the
scene, the cameras and the sensor's noise and holes are drawn on the CPU by NumPy, so a
device changes only the rounding of the casting (the CPU gives the bits it always gave).
"""

import math

import numpy as np
import torch

from .pairs import make_item

ROTATION_DEG = (5.0, 15.0)
TRANSLATION_M = (0.10, 0.30)
MAX_RANGE_M = 4.5  # beyond it the simulated sensor returns nothing
SUPERSAMPLE = 3  # colour samples per pixel per axis; the centre one gives the depth
TEST_SEED_OFFSET = 1_000_003  # held-out scenes come from a disjoint seed range


class Scene:
    """Boxes as tensors: centres (N, 3), half extents (N, 3), yaw (N,), per-face texture
    parameters; box 0 is the room, seen from inside."""

    def __init__(self, rng):
        W, D, Hr = rng.uniform(3.5, 6.0), rng.uniform(3.5, 6.0), rng.uniform(2.4, 3.0)
        self.room = np.array([W, D, Hr])
        boxes = [(np.array([W / 2, D / 2, Hr / 2]), np.array([W / 2, D / 2, Hr / 2]), 0.0)]
        for _ in range(rng.integers(4, 9)):  # furniture on the floor
            h = rng.uniform([0.2, 0.2, 0.2], [0.7, 0.6, 0.6])
            c = np.array([rng.uniform(h[0] + 0.05, W - h[0] - 0.05), rng.uniform(h[1] + 0.05, D - h[1] - 0.05), h[2]])
            yaw = rng.uniform(-math.pi, math.pi) if rng.random() < 0.5 else 0.0
            boxes.append((c, h, yaw))
            if rng.random() < 0.35:  # something standing on it
                h2 = rng.uniform([0.05, 0.05, 0.05], [0.2, 0.2, 0.25])
                boxes.append((c + np.array([0, 0, h[2] + h2[2]]), h2, rng.uniform(-math.pi, math.pi)))
        for _ in range(rng.integers(3, 7)):  # posters: thin boxes flat on the walls
            ph = rng.uniform([0.2, 0.15], [0.6, 0.45])
            z = rng.uniform(0.9, Hr - 0.5)
            wall = rng.integers(4)
            if wall < 2:
                c = np.array([rng.uniform(0.7, W - 0.7), 0.01 if wall == 0 else D - 0.01, z])
                h = np.array([ph[0], 0.012, ph[1]])
            else:
                c = np.array([0.01 if wall == 2 else W - 0.01, rng.uniform(0.7, D - 0.7), z])
                h = np.array([0.012, ph[0], ph[1]])
            boxes.append((c, h, 0.0))
        self.centre = torch.tensor(np.stack([b[0] for b in boxes]), dtype=torch.float32)
        self.half = torch.tensor(np.stack([b[1] for b in boxes]), dtype=torch.float32)
        yaw = torch.tensor([b[2] for b in boxes], dtype=torch.float32)
        c, s, z, o = yaw.cos(), yaw.sin(), torch.zeros_like(yaw), torch.ones_like(yaw)
        self.rot = torch.stack([c, -s, z, s, c, z, z, z, o], -1).reshape(-1, 3, 3)  # box to world
        self.texture = _textures(rng, len(boxes))
        n_lights = rng.integers(1, 3)
        self.lights = torch.tensor(np.stack([[rng.uniform(0.5, W - 0.5), rng.uniform(0.5, D - 0.5), Hr - 0.2]
                                             for _ in range(n_lights)]), dtype=torch.float32)
        self.light_power = torch.tensor(rng.uniform(0.6, 1.0, n_lights), dtype=torch.float32)
        self.ambient = float(rng.uniform(0.25, 0.4))

    def to(self, device):
        """This scene with its tensors on `device` (itself where they are there already)."""
        device = torch.device(device)
        if self.centre.device == device:
            return self
        moved = object.__new__(Scene)
        moved.__dict__ = {k: v.to(device) if torch.is_tensor(v) else v for k, v in self.__dict__.items()}
        moved.texture = {k: v.to(device) for k, v in self.texture.items()}
        return moved

    def inside_furniture(self, p, margin=0.3):
        p = torch.as_tensor(p, dtype=torch.float32, device=self.centre.device)
        local = torch.einsum("nji,nj->ni", self.rot[1:], p - self.centre[1:])
        return bool(((local.abs() < self.half[1:] + margin).all(-1)).any())

    def cast(self, origin, dirs):
        """Nearest hit of rays origin + t * dirs (R, 3): t (R,), box (R,), face (R,),
        face coordinates uv (R, 2) in metres, world normal (R, 3)."""
        o = torch.einsum("nji,nj->ni", self.rot, origin - self.centre)  # ray origin in each box frame
        d = torch.einsum("nji,rj->rni", self.rot, dirs)  # (R, N, 3)
        d = torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9), d)
        t1, t2 = (-self.half - o) / d, (self.half - o) / d
        near, far = torch.minimum(t1, t2), torch.maximum(t1, t2)
        t_in, axis_in = near.max(-1)
        t_out, axis_out = far.min(-1)
        hit = t_out >= t_in.clamp_min(1e-4)
        t = torch.where(hit, t_in, torch.full_like(t_in, float("inf")))
        t[:, 0] = torch.where(hit[:, 0], t_out[:, 0], torch.full_like(t_out[:, 0], float("inf")))  # the room from inside
        t = torch.where(t > 1e-4, t, torch.full_like(t, float("inf")))
        t_best, box = t.min(-1)
        axis = torch.where(box == 0, axis_out.gather(1, box[:, None])[:, 0], axis_in.gather(1, box[:, None])[:, 0])
        d_box = d[torch.arange(len(box), device=box.device), box]  # (R, 3)
        local = o[box] + t_best[:, None] * d_box
        sign = -torch.sign(d_box.gather(1, axis[:, None])[:, 0])  # the normal faces the ray
        face = axis * 2 + (sign > 0).long()
        others = torch.tensor([[1, 2], [0, 2], [0, 1]], device=axis.device)[axis]
        uv = local.gather(1, others)
        n_local = torch.zeros_like(local).scatter_(1, axis[:, None], sign[:, None])
        normal = torch.einsum("rij,rj->ri", self.rot[box], n_local)
        return t_best, box, face, uv, normal

    def shade(self, point, box, face, uv, normal):
        albedo = _evaluate_texture(self.texture, box, face, uv)
        light = torch.full_like(point[:, :1], self.ambient)
        for pos, power in zip(self.lights, self.light_power):
            to = pos - point
            dist2 = to.square().sum(-1, keepdim=True)
            lambert = (normal * to).sum(-1, keepdim=True).clamp_min(0) / dist2.sqrt()
            light = light + power * lambert * 6.0 / (6.0 + dist2)
        return (albedo * light).clamp(0, 1)


def _textures(rng, n_boxes):
    """Per face: a family (0 smooth waves, 1 tiles, 2 stripes / wood), two colours, a
    scale, a phase and four wave vectors."""
    n = (n_boxes, 6)
    return {
        "family": torch.tensor(rng.integers(0, 3, n)),
        "c0": torch.tensor(rng.uniform(0.05, 0.95, n + (3,)), dtype=torch.float32),
        "c1": torch.tensor(rng.uniform(0.05, 0.95, n + (3,)), dtype=torch.float32),
        "scale": torch.tensor(rng.uniform(2.0, 12.0, n), dtype=torch.float32),
        "waves": torch.tensor(rng.normal(0, 1, n + (4, 2)) * rng.uniform(3, 25, n + (4, 1)), dtype=torch.float32),
        "phase": torch.tensor(rng.uniform(0, 2 * math.pi, n + (4,)), dtype=torch.float32),
    }


def _evaluate_texture(tex, box, face, uv):
    p = {k: v[box, face] for k, v in tex.items()}
    waves = torch.sin(torch.einsum("rkj,rj->rk", p["waves"], uv) + p["phase"])  # (R, 4)
    smooth = 0.5 + 0.5 * torch.tanh(1.5 * waves.sum(-1))
    s = uv * p["scale"][:, None]
    cell = torch.floor(s)
    frac = s - cell
    grout = ((frac < 0.06) | (frac > 0.94)).any(-1).float()
    checker = torch.remainder(cell.sum(-1), 2) * 0.7 + 0.15
    tiles = torch.where(grout > 0, torch.full_like(checker, 0.05), checker + 0.1 * waves[:, 0])
    stripes = 0.5 + 0.5 * torch.sin(s[:, 0] * 3 + 2.0 * waves[:, 1] + 0.5 * waves[:, 2])
    value = torch.stack([smooth, tiles, stripes], -1).gather(1, p["family"][:, None])[:, 0].clamp(0, 1)
    return p["c0"] + (p["c1"] - p["c0"]) * value[:, None]


def intrinsics(size):
    """A Kinect-like field of view (about 45 degrees) at a size x size image."""
    f = 1.2 * size
    return np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1]], dtype=np.float64)


def look_at(eye, target):
    f = target - eye
    f = f / np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r = r / np.linalg.norm(r)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([r, np.cross(f, r), f], 1)
    pose[:3, 3] = eye
    return pose


def axis_angle(axis, angle):
    axis = axis / np.linalg.norm(axis)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx


def ray_cast(scene, pose, K, size):
    """RGB (3, H, W) in [0, 1], true depth (H, W) in metres (inf where nothing is hit)
    and the cosine between the ray and the surface normal, on the scene's device."""
    ss = SUPERSAMPLE
    device = scene.centre.device
    offs = (torch.arange(ss, dtype=torch.float32, device=device) + 0.5) / ss
    ys = (torch.arange(size, dtype=torch.float32, device=device)[:, None] + offs[None]).reshape(-1)
    xs = ys.clone()
    v, u = torch.meshgrid(ys, xs, indexing="ij")
    Kinv = torch.tensor(np.linalg.inv(K), dtype=torch.float32, device=device)
    rays = torch.stack([u, v, torch.ones_like(u)], -1).reshape(-1, 3) @ Kinv.T  # camera z = 1
    R = torch.tensor(pose[:3, :3], dtype=torch.float32, device=device)
    eye = torch.tensor(pose[:3, 3], dtype=torch.float32, device=device)
    dirs = rays @ R.T
    t, box, face, uv, normal = scene.cast(eye, dirs)
    point = eye + t[:, None] * dirs
    colour = scene.shade(point, box, face, uv, normal)
    colour = colour.reshape(size, ss, size, ss, 3).mean((1, 3)).permute(2, 0, 1)
    centre = (slice(None), ss // 2, slice(None), ss // 2)
    depth = t.reshape(size, ss, size, ss)[centre]
    cos = ((normal * dirs).sum(-1).abs() / dirs.norm(dim=-1)).reshape(size, ss, size, ss)[centre]
    return colour, depth, cos


def sensor_depth(depth, cos, rng):
    """Kinect-like measurement: axial noise growing with depth (Nguyen et al. 2012), mm
    quantisation, holes at grazing angles, at depth edges, beyond the range, in a few
    blobs and at scattered pixels. 0 = no measurement. (On the CPU: NumPy draws the noise.)"""
    d = depth.cpu().numpy().astype(np.float64)
    valid = np.isfinite(d) & (d < MAX_RANGE_M) & (cos.cpu().numpy() > 0.15)
    d = np.where(np.isfinite(d), d, 0.0)
    sigma = 0.0012 + 0.0019 * np.square(np.clip(d - 0.4, 0, None))
    noisy = np.round((d + rng.normal(0, 1, d.shape) * sigma) * 1000) / 1000
    pad = np.pad(d, 1, mode="edge")
    jump = np.max(np.abs(np.stack([pad[1:-1, 2:], pad[1:-1, :-2], pad[2:, 1:-1], pad[:-2, 1:-1]]) - d), 0)
    valid &= jump < 0.08 * np.maximum(d, 1e-3)
    H, W = d.shape
    yy, xx = np.mgrid[:H, :W]
    for _ in range(rng.integers(0, 4)):
        # (blobs at least 2 pixels across: at the smallest sizes, H / 10 < 2, exactly 2)
        cy, cx = rng.uniform(0, H), rng.uniform(0, W)
        ry, rx = rng.uniform(2, max(2, H / 10)), rng.uniform(2, max(2, W / 10))
        valid &= ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 > 1
    valid &= rng.random(d.shape) > 0.01
    return torch.tensor(np.where(valid, noisy, 0.0), dtype=torch.float32)


def _camera_pair(scene, rng, K, size):
    W, D, Hr = scene.room
    for _ in range(50):
        eye = np.array([rng.uniform(0.6, W - 0.6), rng.uniform(0.6, D - 0.6), rng.uniform(1.0, 1.9)])
        target = np.array([rng.uniform(0.2, W - 0.2), rng.uniform(0.2, D - 0.2), rng.uniform(0.3, 1.6)])
        if np.linalg.norm(target[:2] - eye[:2]) < 1.2 or scene.inside_furniture(eye):
            continue
        pose0 = look_at(eye, target)
        angle = math.radians(rng.uniform(*ROTATION_DEG))
        step = rng.normal(0, 1, 3)
        step *= rng.uniform(*TRANSLATION_M) / np.linalg.norm(step)
        pose1 = np.eye(4)
        pose1[:3, :3] = pose0[:3, :3] @ axis_angle(rng.normal(0, 1, 3), angle)
        pose1[:3, 3] = eye + step
        e1 = pose1[:3, 3]
        if scene.inside_furniture(e1) or not (0.3 < e1[0] < W - 0.3 and 0.3 < e1[1] < D - 0.3 and 0.3 < e1[2] < Hr - 0.3):
            continue
        views = [ray_cast(scene, p, K, size) for p in (pose0, pose1)]
        if all(float((v[1] < MAX_RANGE_M).float().mean()) > 0.8 and float(v[1].min()) > 0.4 for v in views):
            return (pose0, pose1), views
    raise RuntimeError("synthetic: no valid camera pair in 50 tries (a bug in the scene generator)")


SPLITS = ("train", "test")


class SyntheticPairs(torch.utils.data.Dataset):
    """`scenes` procedurally generated rooms, `pairs_per_scene` RGB-D pairs in each; items
    as gave.data.pairs.make_item returns them. split "train" and "test" draw from
    disjoint seed ranges (held-out scenes). device: where the pairs are ray-cast and held
    (a GPU's pairs load in the training process: no loader workers)."""

    def __init__(self, scenes=64, pairs_per_scene=8, size=128, seed=0, split="train", device="cpu"):
        if split not in SPLITS:
            raise ValueError(f"SyntheticPairs: split must be one of {SPLITS}, got {split!r}")
        if scenes < 1 or pairs_per_scene < 1:
            raise ValueError("SyntheticPairs: scenes and pairs_per_scene must be >= 1")
        self.scenes, self.pairs_per_scene, self.size = scenes, pairs_per_scene, size
        self.seed = seed + (TEST_SEED_OFFSET if split == "test" else 0)
        self.device = torch.device(device)

    def __len__(self):
        return self.scenes * self.pairs_per_scene

    def __getitem__(self, i):
        if not 0 <= i < len(self):
            raise IndexError(i)
        scene_id, pair_id = divmod(i, self.pairs_per_scene)
        scene = Scene(np.random.default_rng([self.seed, scene_id])).to(self.device)
        rng = np.random.default_rng([self.seed, scene_id, pair_id + 1])
        K = intrinsics(self.size)
        poses, views = _camera_pair(scene, rng, K, self.size)
        rgbs, depths = [], []
        for colour, depth, cos in views:
            gain = rng.uniform(0.93, 1.07)
            noise = torch.tensor(rng.normal(0, 0.01, colour.shape), dtype=torch.float32, device=self.device)
            rgb = (colour * gain + noise).clamp(0, 1)
            rgbs.append(rgb * 2 - 1)
            depths.append(sensor_depth(depth, cos, rng)[None].to(self.device))
        item = make_item(rgbs, depths, K, poses, f"synthetic-{self.seed}-{scene_id}-{pair_id}")
        return {k: v.to(self.device) if torch.is_tensor(v) else v for k, v in item.items()}
