"""A tiny synthetic BOP dataset, written without rendering (test and benchmark helper).

Each object is a box (half-extents in mm drawn from the seed); its image is the filled convex hull of the
projected box corners, which is the exact silhouette of a convex body, painted with a striped texture over a
random-coloured noisy background. Poses, masks, keypoints and the BOP JSON files are mutually consistent:
``scene_kpts.json`` holds ``cv2.projectPoints`` of ``keypoints.json`` with the pose and K of each image.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from datagen.bop.format import (
    camera_entry,
    gt_entry,
    mask_path,
    mask_visib_path,
    rgb_path,
    scene_dir,
    write_json_atomic,
)

__all__ = ["LINEMOD_K", "write_tiny_bop", "box_corners"]

LINEMOD_K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])

_SHIFT = 4  # sub-pixel bits for cv2 polygon filling


def box_corners(half: np.ndarray) -> np.ndarray:
    """(8, 3) corners of the axis-aligned box with half-extents ``half`` (3,) mm, centred at the origin."""
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)
    return signs * np.asarray(half, np.float64)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _surface_points(half: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) points on the box surface: uniform in the box, one coordinate snapped to a face."""
    pts = rng.uniform(-half, half, size=(n, 3))
    axis = rng.integers(0, 3, size=n)
    side = rng.choice([-1.0, 1.0], size=n)
    pts[np.arange(n), axis] = side * half[axis]
    return pts


def _project(pts: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> np.ndarray:
    rvec, _ = cv2.Rodrigues(R)
    uv, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), rvec, t.reshape(3, 1), K, None)
    return uv.reshape(-1, 2)


def _silhouette(corners_2d: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    hull = cv2.convexHull(np.round(corners_2d * (1 << _SHIFT)).astype(np.int32))
    m = np.zeros(hw, np.uint8)
    cv2.fillConvexPoly(m, hull, 255, lineType=cv2.LINE_8, shift=_SHIFT)
    return m


def _bbox(m: np.ndarray) -> list[int]:
    ys, xs = np.nonzero(m)
    if ys.size == 0:
        return [-1, -1, 0, 0]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


def write_tiny_bop(root, n_images: int = 8, size: tuple[int, int] = (480, 640), obj_ids=(1,),
                   split: str = "train_render", seed: int = 0, num_kpts: int = 9, *, rgb_ext: str = "jpg",
                   with_scene_kpts: bool = True, jpeg_quality: int = 95, scene_id: int = 0,
                   K: np.ndarray | None = None, distance_mm: tuple[float, float] = (600.0, 900.0),
                   mask_png_params: tuple = (cv2.IMWRITE_PNG_COMPRESSION, 3), instances: tuple | None = None) -> Path:
    """Write a small BOP dataset with ``n_images`` images into ``root`` (one scene of ``split``).

    Every image shows every object of ``obj_ids`` once (drawn far to near, so nearer ones occlude).
    Keypoints per object: ``num_kpts - 1`` points on the box surface, then the box centre (the origin).
    Calling it again with another ``split`` adds that split to the same root (the objects are the same
    for the same ``seed``).

    Args:
        root: dataset folder (created).
        size: (height, width) of the images in pixels.
        rgb_ext: "jpg" or "png".
        with_scene_kpts: write ``scene_kpts.json`` (real BOP splits have none).
        K: (3, 3) intrinsics; the LINEMOD camera by default.
        distance_mm: range of the object distance (the boxes are 60..100 mm long).
        mask_png_params: ``cv2.imwrite`` flags of the mask PNGs. The default, an explicit zlib level, gives
            zlib's default strategy (as PIL and bop_toolkit write); ``()`` is OpenCV's own default, the RLE
            strategy, whose files decode about 2x slower.
        instances: the object ids shown in every image, in scene_gt order; an id may repeat (two instances
            of one object). Default: each of ``obj_ids`` once.
    Returns:
        ``Path(root)``.
    """
    root = Path(root)
    H, W = size
    K = LINEMOD_K.copy() if K is None else np.asarray(K, np.float64)
    obj_rng = np.random.default_rng([seed, 0])
    objects = {}
    for oid in obj_ids:
        half = obj_rng.uniform([30.0, 22.0, 15.0], [50.0, 38.0, 30.0])
        kp = np.concatenate([_surface_points(half, num_kpts - 1, obj_rng), np.zeros((1, 3))])
        colour = obj_rng.uniform(60, 255, size=3)
        objects[int(oid)] = {"half": half, "kpts": kp, "colour": colour,
                             "freq": obj_rng.uniform(0.05, 0.25, size=2)}

    (root / "models").mkdir(parents=True, exist_ok=True)
    write_json_atomic(root / "camera.json", {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2],
                                             "width": W, "height": H, "depth_scale": 1.0})
    info, kp_json = {}, {}
    for oid, o in objects.items():
        h = o["half"]
        info[oid] = {"diameter": float(2 * np.linalg.norm(h)), "min_x": -h[0], "min_y": -h[1], "min_z": -h[2],
                     "size_x": 2 * h[0], "size_y": 2 * h[1], "size_z": 2 * h[2]}
        kp_json[oid] = {"fps": o["kpts"][:-1], "center": o["kpts"][-1]}
        _write_box_ply(root / "models" / f"obj_{oid:06d}.ply", h)
    write_json_atomic(root / "models" / "models_info.json", info)
    write_json_atomic(root / "keypoints.json", kp_json)

    scene = scene_dir(root, split, scene_id)
    for sub in ("rgb", "mask", "mask_visib"):
        (scene / sub).mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([seed, 1, scene_id, sum(map(ord, split))])
    scene_gt, scene_cam, scene_info, scene_kp = {}, {}, {}, {}
    for im in range(n_images):
        bg = rng.uniform(0, 255, size=3).astype(np.float32)
        noise = rng.normal(0, 12, size=(-(-H // 4), -(-W // 4), 3)).astype(np.float32)
        img = bg + cv2.resize(noise, (W, H), interpolation=cv2.INTER_LINEAR)
        poses = []
        for oid in (objects if instances is None else instances):
            R = _random_rotation(rng)
            z = rng.uniform(*distance_mm)
            u, v = rng.uniform(0.3, 0.7) * W, rng.uniform(0.3, 0.7) * H
            t = np.array([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z])
            poses.append((oid, R, t))
        full = [_silhouette(_project(box_corners(objects[oid]["half"]), R, t, K), (H, W)) for oid, R, t in poses]
        order = np.argsort([-p[2][2] for p in poses], kind="stable")  # far to near
        occluder = np.zeros((H, W), bool)
        visib = [None] * len(poses)
        for j in order[::-1]:                                           # near to far for visibility
            visib[j] = (full[j] > 0) & ~occluder
            occluder |= full[j] > 0
        for j in order:                                                  # paint far to near
            o = objects[poses[j][0]]
            ys, xs = np.nonzero(full[j])
            stripes = 0.65 + 0.35 * np.sin(xs * o["freq"][0] + ys * o["freq"][1])
            img[ys, xs] = o["colour"][None, :] * stripes[:, None]
        bgr = np.clip(img, 0, 255).astype(np.uint8)
        params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if rgb_ext == "jpg" else []
        ok, buf = cv2.imencode("." + rgb_ext, bgr, params)
        assert ok
        rgb_path(scene, im, rgb_ext).write_bytes(buf.tobytes())
        scene_gt[im], scene_cam[im], scene_info[im], scene_kp[im] = [], camera_entry(K, 1.0), [], []
        for j, (oid, R, t) in enumerate(poses):
            cv2.imwrite(str(mask_path(scene, im, j)), full[j], list(mask_png_params))
            cv2.imwrite(str(mask_visib_path(scene, im, j)), visib[j].astype(np.uint8) * 255, list(mask_png_params))
            n_all, n_vis = int(np.count_nonzero(full[j])), int(np.count_nonzero(visib[j]))
            scene_gt[im].append(gt_entry(R, t, oid))
            scene_info[im].append({"bbox_obj": _bbox(full[j]), "bbox_visib": _bbox(visib[j]),
                                   "px_count_all": n_all, "px_count_valid": n_all, "px_count_visib": n_vis,
                                   "visib_fract": n_vis / n_all if n_all else 0.0})
            scene_kp[im].append({"obj_id": oid, "kpts_2d": _project(objects[oid]["kpts"], R, t, K)})
    write_json_atomic(scene / "scene_gt.json", scene_gt)
    write_json_atomic(scene / "scene_camera.json", scene_cam)
    write_json_atomic(scene / "scene_gt_info.json", scene_info)
    if with_scene_kpts:
        write_json_atomic(scene / "scene_kpts.json", scene_kp)
    return root


def _write_box_ply(path: Path, half: np.ndarray) -> None:
    """ASCII PLY of the box (8 vertices, 12 triangles), mm."""
    v = box_corners(half)
    # corner index = 4*ix + 2*iy + iz
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tris = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    lines = ["ply", "format ascii 1.0", f"element vertex {len(v)}", "property float x", "property float y",
             "property float z", f"element face {len(tris)}", "property list uchar int vertex_indices",
             "end_header"]
    lines += [f"{p[0]:.6f} {p[1]:.6f} {p[2]:.6f}" for p in v]
    lines += [f"3 {a} {b} {c}" for a, b, c in tris]
    path.write_text("\n".join(lines) + "\n")


REAL_K2 = np.array([[600.0, 0.0, 318.0], [0.0, 601.5, 245.0], [0.0, 0.0, 1.0]])


def write_downloaded_bop(root, seed: int = 0, n_images: int = 4, size: tuple[int, int] = (480, 640)) -> dict:
    """A small dataset laid out exactly as a downloaded BOP dataset (``lm``, ``lmo``): splits ``train`` (scene 0)
    and ``test`` (scenes 0 and 1, whose cameras differ), PNG rgb, the models only in ``models_eval/``, no
    ``keypoints.json``, no ``scene_kpts.json``, a ``test_targets_bop19.json``. Every image shows object 1 twice
    and object 2 once (the objects of :func:`write_tiny_bop` with the same ``seed``); in test scene 0, image 1,
    instance 0 is cut to a visible fraction of 0.05 (its ``mask_visib`` and ``scene_gt_info.json`` agree).

    Returns {"root", "targets": [(scene_id, im_id, obj_id)] listed in the targets file, "low": (scene_id,
    im_id, inst) the 0.05 instance}."""
    from datagen.bop.format import load_json
    root = Path(root)
    common = dict(size=size, obj_ids=(1, 2), seed=seed, rgb_ext="png", with_scene_kpts=False, instances=(1, 2, 1))
    write_tiny_bop(root, n_images=n_images, split="train", scene_id=0, **common)
    write_tiny_bop(root, n_images=n_images, split="test", scene_id=0, **common)
    write_tiny_bop(root, n_images=n_images, split="test", scene_id=1, K=REAL_K2, **common)
    (root / "keypoints.json").unlink()
    (root / "models").rename(root / "models_eval")
    # one instance barely visible: keep its first 5% of visible pixels (row-major)
    scene, im, inst = 0, 1, 0
    sdir = scene_dir(root, "test", scene)
    mpath = mask_visib_path(sdir, im, inst)
    m = cv2.imread(str(mpath), cv2.IMREAD_GRAYSCALE) > 0
    info = load_json(sdir / "scene_gt_info.json")
    n_all = info[str(im)][inst]["px_count_all"]
    keep = int(round(0.05 * n_all))
    ys, xs = np.nonzero(m)
    cut = np.zeros_like(m)
    cut[ys[:keep], xs[:keep]] = True
    cv2.imwrite(str(mpath), cut.astype(np.uint8) * 255, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    info[str(im)][inst].update({"px_count_visib": keep, "visib_fract": keep / n_all, "bbox_visib": _bbox(cut)})
    write_json_atomic(sdir / "scene_gt_info.json", info)
    targets = [(0, 0, 1), (0, 1, 1), (0, 2, 1), (1, 1, 1), (1, 3, 1), (0, 0, 2), (1, 2, 2)]
    write_json_atomic(root / "test_targets_bop19.json",
                      [{"im_id": i, "inst_count": 2 if o == 1 else 1, "obj_id": o, "scene_id": s}
                       for s, i, o in targets])
    return {"root": root, "targets": targets, "low": (scene, im, inst)}
