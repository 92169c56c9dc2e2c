"""The project's embedded demo objects, made procedurally and deterministically.

Each object is one closed, genus-0 surface built on a grid of rings between two poles (a deformed sphere or a
tube swept along a curved spine), so it is watertight; its UVs follow the grid (u around, v along) and carry a
procedural texture (hue gradients, checker, stripes, smooth noise, spots) that differs over the surface, so
that appearance as well as shape tells the pose. None has a rotational or mirror symmetry. Sizes are
LINEMOD-like (diameter 100-250 mm); coordinates are millimetres in the BOP ``lm`` frame (the origin at the
bounding-box centre).

Files (``make_demo_assets(out_dir)``)::

    out_dir/objects/demo_01_gourd.obj  .mtl  .png      one OBJ + MTL (map_Kd) + 512x512 PNG per object
    out_dir/README.md                                  what they are, with their measured sizes

Regenerate with ``python -m datagen.models.assets [--out DIR]`` (default: the repository's ``assets/``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from ..bop.files import atomic_write_bytes
from .mesh import diameter

__all__ = ["DemoObject", "DemoGeometry", "DEMO_OBJECTS", "build_object", "make_texture", "write_textured_obj",
           "make_demo_assets", "grid_surface", "TEXTURE_SIZE"]

log = logging.getLogger(__name__)

TEXTURE_SIZE = 512
_DEFAULT_OUT = Path(__file__).resolve().parents[2] / "assets"


@dataclass
class DemoGeometry:
    """A textured triangle mesh, mm, BOP lm frame.

    vertices: (N, 3) float64 mm; faces: (F, 3) int64 into vertices (outward, counter-clockwise);
    uv: (T, 2) float64 texture coordinates; faces_uv: (F, 3) int64 into uv; texture: (H, W, 3) uint8.
    """
    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    faces_uv: np.ndarray
    texture: np.ndarray


@dataclass(frozen=True)
class DemoObject:
    """One demo object's recipe: BOP object id, name (files ``demo_<id:02d>_<name>.*``), diameter after scaling
    (mm), a one-line description, the shape builder and the texture's seed and hues."""
    obj_id: int
    name: str
    diameter_mm: float
    description: str
    shape: Callable[[], tuple]          # -> (rings (S, A, 3), pole0 (3,), pole1 (3,)) in arbitrary units
    texture_seed: int
    palette: tuple                      # base hues in 0..1

    @property
    def stem(self) -> str:
        return f"demo_{self.obj_id:02d}_{self.name}"


# ------------------------------------------------------------------------------------------ mesh grid


def grid_surface(rings: np.ndarray, pole0: np.ndarray, pole1: np.ndarray):
    """A closed surface through S rings of A points, capped by two poles.

    Args:
        rings: (S, A, 3) ring points, ring 0 next to ``pole0``; points go around each ring in the same sense.
        pole0, pole1: (3,) the two end points.
    Returns:
        vertices (S*A + 2, 3), faces (2*A*S, 3), uv (S*(A+1) + 2*A, 2), faces_uv (2*A*S, 3). Vertices are
        [pole0, rings row by row, pole1]; a ring's seam (u = 0 and u = 1) shares vertices but not UVs. Faces
        are oriented so that the enclosed volume is positive (outward normals).
    """
    S, A, _ = rings.shape
    verts = np.concatenate([pole0[None], rings.reshape(-1, 3), pole1[None]]).astype(np.float64)
    last = S * A + 1

    def vid(i, j):  # ring i, point j (j wraps)
        return 1 + i * A + (j % A)

    # UVs: ring grid (S, A + 1) with v from 1 (pole0 side) to 0, then one pole UV per column at each end
    us = np.arange(A + 1) / A
    vs = 1.0 - (np.arange(S) + 1.0) / (S + 1.0)
    grid_uv = np.stack(np.meshgrid(us, vs, indexing="xy"), axis=-1).reshape(-1, 2)
    mid = (np.arange(A) + 0.5) / A
    pole_uv = np.concatenate([np.stack([mid, np.ones(A)], 1), np.stack([mid, np.zeros(A)], 1)])
    uv = np.concatenate([grid_uv, pole_uv])

    def tid(i, j):  # ring i, column j (0..A, no wrap)
        return i * (A + 1) + j

    p0_t, p1_t = S * (A + 1), S * (A + 1) + A
    j = np.arange(A)
    f, ft = [], []
    f.append(np.stack([np.zeros(A, np.int64), vid(0, j), vid(0, j + 1)], 1))
    ft.append(np.stack([p0_t + j, tid(0, j), tid(0, j + 1)], 1))
    for i in range(S - 1):
        a, b, c, d = vid(i, j), vid(i, j + 1), vid(i + 1, j + 1), vid(i + 1, j)
        ta, tb, tc, td = tid(i, j), tid(i, j + 1), tid(i + 1, j + 1), tid(i + 1, j)
        f += [np.stack([a, d, c], 1), np.stack([a, c, b], 1)]
        ft += [np.stack([ta, td, tc], 1), np.stack([ta, tc, tb], 1)]
    f.append(np.stack([np.full(A, last), vid(S - 1, j + 1), vid(S - 1, j)], 1))
    ft.append(np.stack([p1_t + j, tid(S - 1, j + 1), tid(S - 1, j)], 1))
    faces = np.concatenate(f).astype(np.int64)
    faces_uv = np.concatenate(ft).astype(np.int64)
    tri = verts[faces]
    volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
    if volume < 0:
        faces, faces_uv = faces[:, [0, 2, 1]], faces_uv[:, [0, 2, 1]]
    return verts, faces, uv, faces_uv


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _sphere_dirs(S: int, A: int) -> np.ndarray:
    """(S, A, 3) unit directions on S latitude rings (poles excluded) of A longitudes; pole0 = +z."""
    theta = np.pi * (np.arange(S) + 1.0) / (S + 1.0)
    phi = 2.0 * np.pi * np.arange(A) / A
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    return np.stack([st * np.cos(phi)[None], st * np.sin(phi)[None], np.repeat(ct, A, axis=1)], axis=-1)


def _bump(d: np.ndarray, centre, width: float) -> np.ndarray:
    """Smooth bump on the unit sphere: 1 at ``centre``, falling off with angular ``width`` (radians)."""
    c = _unit(np.asarray(centre, np.float64))
    return np.exp((d @ c - 1.0) / (width * width))


def _radial(S: int, A: int, radius: Callable[[np.ndarray], np.ndarray]):
    d = _sphere_dirs(S, A)
    rings = d * radius(d)[..., None]
    z = np.array([[0.0, 0.0, 1.0]])
    return rings, (z * radius(z))[0], (-z * radius(-z))[0]


def _sweep(S: int, A: int, spine: Callable, radius: Callable):
    """Tube along ``spine(s)`` (s in 0..1 -> (3,)) with cross-section radius ``radius(s, a)`` (a: angle around,
    measured in a parallel-transported frame); the ends close at the spine's end points. Rings are spaced
    densely near the ends (s = (1 - cos(pi t)) / 2) so that the rounded caps are smooth."""
    t = (np.arange(S) + 1.0) / (S + 1.0)
    s = (1.0 - np.cos(np.pi * t)) / 2.0
    fine = np.linspace(0.0, 1.0, 2001)
    pts = np.stack([spine(x) for x in fine])
    tang = _unit(np.gradient(pts, fine, axis=0))
    # parallel transport of a normal along the spine (deterministic rotation-minimising frame)
    n = np.cross(tang[0], [0.0, 0.0, 1.0] if abs(tang[0][2]) < 0.9 else [1.0, 0.0, 0.0])
    normals = np.empty_like(tang)
    normals[0] = _unit(n)
    for k in range(1, len(fine)):
        n = normals[k - 1] - tang[k] * (normals[k - 1] @ tang[k])
        normals[k] = _unit(n)
    idx = np.clip(np.searchsorted(fine, s), 0, len(fine) - 1)
    c = np.stack([spine(x) for x in s])
    T = tang[idx]
    N = _unit(normals[idx] - T * np.einsum("ij,ij->i", normals[idx], T)[:, None])
    B = np.cross(T, N)
    a = 2.0 * np.pi * np.arange(A) / A
    r = radius(s[:, None], a[None, :])  # (S, A)
    rings = c[:, None, :] + r[..., None] * (np.cos(a)[None, :, None] * N[:, None, :]
                                            + np.sin(a)[None, :, None] * B[:, None, :])
    return rings, np.asarray(spine(0.0), np.float64), np.asarray(spine(1.0), np.float64)


def _end_cap(s, e0: float, e1: float):
    """Round-end factor in 0..1: a quarter ellipse over the first e0 and the last e1 of the spine."""
    a = np.clip(s / e0, 0.0, 1.0)
    b = np.clip((1.0 - s) / e1, 0.0, 1.0)
    return np.sqrt(1.0 - (1.0 - a) ** 2) * np.sqrt(1.0 - (1.0 - b) ** 2)


# -------------------------------------------------------------------------------------------- objects


def _gourd():
    """An egg-shaped body, fat at one end, with three knobs of different sizes and a broad spout."""
    def radius(d):
        x, y, z = d[..., 0], d[..., 1], d[..., 2]
        base = 1.0 / np.sqrt(x ** 2 + (y / 0.74) ** 2 + (z / 0.6) ** 2)
        base = base * (1.0 + 1.6 * (0.30 * x + 0.16 * x * y - 0.18 * y * z + 0.12 * z ** 3))
        knobs = 1.2 * (0.48 * _bump(d, [-0.45, 0.75, 0.55], 0.45) + 0.32 * _bump(d, [-0.35, -0.55, 0.75], 0.32)
                       + 0.24 * _bump(d, [-0.8, -0.3, -0.6], 0.3))
        spout = 1.25 * _bump(d, [0.55, -0.62, 0.55], 0.32) + 0.35 * _bump(d, [0.75, -0.3, 0.3], 0.22)
        return base + knobs + spout
    return _radial(50, 80, radius)


def _horn():
    """A tube curled along one turn of a helix: a thick rounded base with a collar, a thin tip, a twisted oval
    section. The helix makes it chiral (its mirror image curls the other way), the taper removes the
    half-turn symmetry."""
    def spine(s):
        th = 2.0 * np.pi * s
        return np.array([0.7 * np.cos(th), 0.7 * np.sin(th), 1.5 * s])

    def radius(s, a):
        r = 0.45 * (1.0 - 0.75 * s) + 0.08 * np.exp(-((s - 0.22) / 0.09) ** 2)
        oval = 1.0 + 0.22 * np.cos(2.0 * (a - 2.2 * s))
        return r * oval * _end_cap(s, 0.12, 0.04)
    return _sweep(84, 48, spine, radius)


# tuber: r(d) = ellipsoid(d) * (1 + linear + quadratic + cubic terms in d) + two broad bumps
_TUBER_LIN = (0.39, 0.19, -0.24)                                    # x, y, z
_TUBER_QUAD = (-0.03, -0.04, 0.35, -0.14, 0.21, 0.02)              # xx, yy, zz, xy, yz, zx
_TUBER_CUB = (0.12, 0.0, 0.05, 0.06, 0.01, 0.08, 0.04, 0.15, 0.22, -0.01)  # xxx yyy zzz xxy xxz yyx yyz zzx zzy xyz
_TUBER_BUMPS = (((-0.11, 0.24, -0.96), 0.34, 0.49), ((0.3, -0.51, -0.8), 0.57, 0.35))  # direction, height, width


def _tuber():
    """A lumpy potato: an ellipsoid bent by low-order polynomial terms, with two broad lobes underneath."""
    def radius(d):
        x, y, z = d[..., 0], d[..., 1], d[..., 2]
        base = 1.0 / np.sqrt(x ** 2 + (y / 0.8) ** 2 + (z / 0.65) ** 2)
        terms = ((x, y, z), (x * x, y * y, z * z, x * y, y * z, z * x),
                 (x ** 3, y ** 3, z ** 3, x * x * y, x * x * z, y * y * x, y * y * z, z * z * x, z * z * y, x * y * z))
        p = 1.0
        for coeffs, monomials in zip((_TUBER_LIN, _TUBER_QUAD, _TUBER_CUB), terms):
            for c, m in zip(coeffs, monomials):
                p = p + c * m
        r = base * np.clip(p, 0.35, None)
        for centre, h, w in _TUBER_BUMPS:
            r = r + h * _bump(d, centre, w)
        return r
    return _radial(50, 80, radius)


DEMO_OBJECTS: tuple[DemoObject, ...] = (
    DemoObject(1, "gourd", 160.0, "egg-shaped body, fat at one end, with three knobs and a broad spout",
               _gourd, 11, (0.02, 0.12, 0.58)),
    DemoObject(2, "horn", 190.0, "tapering tube curled along one turn of a helix, twisted oval section",
               _horn, 22, (0.33, 0.5, 0.83)),
    DemoObject(3, "tuber", 130.0, "lumpy potato: a polynomially bent ellipsoid with two lobes",
               _tuber, 33, (0.62, 0.08, 0.16)),
)


# -------------------------------------------------------------------------------------------- texture


def _hsv_to_rgb(h, s, v):
    """Arrays in 0..1 -> (..., 3) float RGB in 0..1."""
    h = np.mod(h, 1.0) * 6.0
    i = np.floor(h).astype(np.int64) % 6
    f = h - np.floor(h)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    table = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)]
    out = np.zeros(h.shape + (3,))
    for k, (r, g, b) in enumerate(table):
        m = i == k
        out[m] = np.stack([r[m], g[m], b[m]], -1)
    return out


class _Rand:
    """A tiny counter-based generator (splitmix64), so that the assets do not depend on numpy's streams."""

    def __init__(self, seed: int):
        self.seed = np.uint64(seed)
        self.count = 0

    def uniform(self, low: float = 0.0, high: float = 1.0, size=None):
        n = int(np.prod(size)) if size is not None else 1
        k = np.arange(self.count, self.count + n, dtype=np.uint64)
        self.count += n
        with np.errstate(over="ignore"):
            z = self.seed * np.uint64(0x9E3779B97F4A7C15) + (k + np.uint64(1)) * np.uint64(0xBF58476D1CE4E5B9)
            z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
            z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
            z = z ^ (z >> np.uint64(31))
        u = (z >> np.uint64(11)).astype(np.float64) / float(2 ** 53)
        u = low + (high - low) * u
        return u.reshape(size) if size is not None else float(u[0])


def _periodic_noise(rng: _Rand, size: int, cells: int) -> np.ndarray:
    """(size, size) smooth value noise in 0..1, periodic in both directions (no seam at u = 0 / 1)."""
    g = rng.uniform(size=(cells, cells))
    x = np.arange(size) * cells / size
    i0 = np.floor(x).astype(np.int64)
    f = x - i0
    f = f * f * (3 - 2 * f)
    i1 = (i0 + 1) % cells
    i0 = i0 % cells
    rows = g[i0] * (1 - f)[:, None] + g[i1] * f[:, None]
    return rows[:, i0] * (1 - f)[None, :] + rows[:, i1] * f[None, :]


def make_texture(seed: int, palette, size: int = TEXTURE_SIZE) -> np.ndarray:
    """A procedural texture: (size, size, 3) uint8, row 0 = top (v = 1), periodic in u.

    Layers: a hue that drifts along u and v between the palette colours, an 8x8 checker of two brightness
    levels, diagonal stripes, two octaves of smooth noise and a dozen coloured spots; every region of the
    surface gets a different look, so the texture disambiguates the pose.
    """
    rng = _Rand(seed)
    yy, xx = np.meshgrid((np.arange(size) + 0.5) / size, (np.arange(size) + 0.5) / size, indexing="ij")
    u, v = xx, 1.0 - yy
    pal = np.asarray(palette, np.float64)
    w = (np.sin(2 * np.pi * u) + 1.0) / 2.0
    hue = pal[0] * (1 - w) + pal[1] * w + 0.12 * (v - 0.5)
    band = np.abs(v - 0.5) < 0.08
    hue = np.where(band, pal[2], hue)
    noise = 0.65 * _periodic_noise(rng, size, 6) + 0.35 * _periodic_noise(rng, size, 24)
    sat = 0.55 + 0.35 * noise
    checker = ((np.floor(u * 8) + np.floor(v * 8)) % 2).astype(np.float64)
    val = 0.55 + 0.25 * checker + 0.2 * noise
    stripes = np.sin(2 * np.pi * (4 * u + 6 * v)) > 0.75
    val = np.where(stripes, val * 0.45, val)
    rgb = _hsv_to_rgb(hue, sat, val)
    for _ in range(12):
        cu, cv, rad = rng.uniform(), rng.uniform(0.1, 0.9), rng.uniform(0.02, 0.06)
        du = np.abs(u - cu)
        du = np.minimum(du, 1.0 - du)
        m = du ** 2 + (v - cv) ** 2 < rad ** 2
        rgb[m] = _hsv_to_rgb(np.array([rng.uniform()]), np.array([0.9]), np.array([0.95]))[0]
    return np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------------------------- build


def build_object(obj: DemoObject | str) -> DemoGeometry:
    """Build one demo object: scaled to its diameter, centred on its bounding-box centre, with its texture."""
    if isinstance(obj, str):
        by_name = {o.name: o for o in DEMO_OBJECTS}
        if obj not in by_name:
            raise ValueError(f"unknown demo object {obj!r} (known: {', '.join(by_name)})")
        obj = by_name[obj]
    rings, p0, p1 = obj.shape()
    verts, faces, uv, faces_uv = grid_surface(rings, p0, p1)
    verts = verts * (obj.diameter_mm / diameter(verts))
    verts = verts - (verts.min(axis=0) + verts.max(axis=0)) / 2.0
    verts = np.round(verts, 4)  # what the OBJ stores, so the in-memory object equals the file
    return DemoGeometry(vertices=verts, faces=faces, uv=uv, faces_uv=faces_uv,
                        texture=make_texture(obj.texture_seed, obj.palette))


# ---------------------------------------------------------------------------------------------- write


def write_textured_obj(path: str | Path, geom: DemoGeometry, name: str) -> list[Path]:
    """Write ``path`` (.obj, mm), its ``.mtl`` (opaque, ``map_Kd``) and the texture ``.png`` beside it.

    Returns:
        [obj, mtl, png] paths.
    """
    import io

    path = Path(path)
    mtl, png = path.with_suffix(".mtl"), path.with_suffix(".png")
    buf = io.BytesIO()
    Image.fromarray(geom.texture, "RGB").save(buf, format="PNG", optimize=True)
    atomic_write_bytes(png, buf.getvalue(), unique=True)
    atomic_write_bytes(mtl, (f"# {name}: datagen demo object material (opaque)\nnewmtl {name}\n"
                        "Ka 1.000000 1.000000 1.000000\nKd 1.000000 1.000000 1.000000\n"
                        "Ks 0.150000 0.150000 0.150000\nNs 20.000000\nd 1.000000\nillum 2\n"
                        f"map_Kd {png.name}\n").encode(), unique=True)
    lines = [f"# {name}: datagen demo object, millimetres, origin at the bounding-box centre",
             f"# {len(geom.vertices)} vertices, {len(geom.faces)} faces", f"mtllib {mtl.name}", f"o {name}"]
    lines += [f"v {x:.4f} {y:.4f} {z:.4f}" for x, y, z in geom.vertices]
    lines += [f"vt {a:.6f} {b:.6f}" for a, b in geom.uv]
    lines.append(f"usemtl {name}")
    f1, t1 = geom.faces + 1, geom.faces_uv + 1
    lines += [f"f {a}/{ta} {b}/{tb} {c}/{tc}" for (a, b, c), (ta, tb, tc) in zip(f1.tolist(), t1.tolist())]
    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode(), unique=True)
    return [path, mtl, png]


def _readme(rows: list[dict]) -> str:
    table = "\n".join(
        f"| {r['id']} | `objects/{r['stem']}.obj` | {r['description']} | {r['faces']} | {r['vertices']} | "
        f"{r['diameter']:.1f} | {r['size'][0]:.1f} x {r['size'][1]:.1f} x {r['size'][2]:.1f} |" for r in rows)
    return f"""# Embedded demo assets

Made by the project itself (`datagen/models/assets.py`), deterministically; regenerate with

    python -m datagen.models.assets            # writes assets/objects/ and this README

## Objects (`objects/`)

Each object is an OBJ (millimetres, origin at the bounding-box centre as in the BOP `lm` models), an MTL
naming its texture (`map_Kd`, opaque) and a {TEXTURE_SIZE}x{TEXTURE_SIZE} procedural PNG texture. Every object is
one closed (watertight, genus-0) surface built on a grid of rings between two poles, with UVs that follow the
grid (u around, v along); the texture (hue drift, checker, stripes, smooth noise, spots) varies over the
surface so that appearance as well as shape identifies the pose. None has a rotational or mirror symmetry
(`tests/test_assets.py` checks that every 180-degree rotation about a principal axis, every principal mirror
and the point reflection move the vertices by more than 5% of the diameter on average), so evaluate them with
ADD, not ADD-S. Load them with `datagen.models.mesh.load_mesh(path, units="mm")`.

| id | file | shape | faces | vertices | diameter (mm) | size x, y, z (mm) |
|---|---|---|---|---|---|---|
{table}

Licence: generated by this project's code; no third-party content.
"""


def make_demo_assets(out_dir: str | Path = _DEFAULT_OUT) -> list[Path]:
    """Write every demo object into ``out_dir/objects/`` (OBJ + MTL + PNG) and ``out_dir/README.md``.

    Returns:
        the OBJ paths, in object-id order.
    """
    out_dir = Path(out_dir)
    objs, rows = [], []
    for obj in DEMO_OBJECTS:
        geom = build_object(obj)
        path = out_dir / "objects" / f"{obj.stem}.obj"
        write_textured_obj(path, geom, obj.stem)
        objs.append(path)
        size = geom.vertices.max(axis=0) - geom.vertices.min(axis=0)
        rows.append({"id": obj.obj_id, "stem": obj.stem, "description": obj.description,
                     "faces": len(geom.faces), "vertices": len(geom.vertices),
                     "diameter": diameter(geom.vertices), "size": size})
        log.info("%s: %d faces, diameter %.2f mm", path, len(geom.faces), rows[-1]["diameter"])
    atomic_write_bytes(out_dir / "README.md", _readme(rows).encode(), unique=True)
    return objs


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(prog="python -m datagen.models.assets", description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(_DEFAULT_OUT), help="assets folder (default: %(default)s)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    make_demo_assets(args.out)
