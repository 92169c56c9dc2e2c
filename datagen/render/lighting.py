"""Lights and materials of a rendered frame, and their random sampling (``render.lighting``, ``render.material``).

Lights are given in the camera frame (BOP/OpenCV: x right, y down, z forward); positions in mm; colours are
linear RGB. Colour temperature follows a black body (:func:`kelvin_to_rgb`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Light", "Lighting", "default_lighting", "sample_lighting", "sample_material", "kelvin_to_rgb",
           "DEFAULT_MATERIAL"]

DEFAULT_MATERIAL = {"metallic": 0.0, "roughness": 0.7, "color_gain": 1.0}


def kelvin_to_rgb(temperature_k: float) -> np.ndarray:
    """Linear RGB (3,) float of a black body at ``temperature_k`` (1000..40000 K), scaled to luminance 1.

    Uses the usual piecewise fit of the CIE 1964 black-body colours in sRGB (Tanner Helland's), decoded to
    linear light; 6600 K is about white."""
    t = float(np.clip(temperature_k, 1000.0, 40000.0)) / 100.0
    if t <= 66.0:
        r = 255.0
        g = 99.4708025861 * math.log(t) - 161.1195681661
        b = 0.0 if t <= 19.0 else 138.5177312231 * math.log(t - 10.0) - 305.0447927307
    else:
        r = 329.698727446 * (t - 60.0) ** -0.1332047592
        g = 288.1221695283 * (t - 60.0) ** -0.0755148492
        b = 255.0
    srgb = np.clip(np.array([r, g, b]) / 255.0, 0.0, 1.0)
    lin = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)
    lum = float(lin @ np.array([0.2126, 0.7152, 0.0722]))
    return lin / lum


@dataclass
class Light:
    """One light, in the camera frame (OpenCV axes).

    kind: ``'directional'`` or ``'point'``.
    intensity: directional: irradiance on a surface facing the light (pyrender units; about 1..5 looks
        right); point: radiant intensity in mm units, the irradiance at distance d mm being intensity / d**2.
    direction: (3,) unit vector, the direction the light travels (directional lights).
    position: (3,) mm (point lights).
    color: (3,) linear RGB, see :func:`kelvin_to_rgb`.
    temperature_k: the colour temperature the colour came from, if any (for the record).
    """

    kind: str
    intensity: float
    direction: np.ndarray | None = None
    position: np.ndarray | None = None
    color: np.ndarray = field(default_factory=lambda: np.ones(3))
    temperature_k: float | None = None

    def __post_init__(self):
        if self.kind not in ("directional", "point"):
            raise ValueError(f"Light.kind must be 'directional' or 'point', got {self.kind!r}")
        if not (np.isfinite(self.intensity) and self.intensity >= 0):
            raise ValueError(f"Light.intensity must be finite and >= 0, got {self.intensity!r}")
        self.color = np.asarray(self.color, dtype=np.float64).reshape(3)
        if self.kind == "directional":
            if self.direction is None:
                raise ValueError("a directional Light needs direction (3,)")
            d = np.asarray(self.direction, dtype=np.float64).reshape(3)
            norm = np.linalg.norm(d)
            if not np.isfinite(norm) or norm == 0:
                raise ValueError(f"Light.direction must be a non-zero finite (3,) vector, got {self.direction!r}")
            self.direction = d / norm
        else:
            if self.position is None:
                raise ValueError("a point Light needs position (3,) mm")
            self.position = np.asarray(self.position, dtype=np.float64).reshape(3)
            if not np.all(np.isfinite(self.position)):
                raise ValueError(f"Light.position must be finite, got {self.position!r}")


@dataclass
class Lighting:
    """Ambient level (0..1, times white) and a list of :class:`Light` in the camera frame."""

    ambient: float = 0.3
    lights: list = field(default_factory=list)


def default_lighting() -> Lighting:
    """The fixed light used when ``lighting`` is None: ambient 0.35 and one white directional light from
    the upper left, behind the camera."""
    return Lighting(ambient=0.35, lights=[Light("directional", 2.5, direction=np.array([0.3, 0.4, 1.0]))])


def _pair(v) -> tuple[float, float]:
    return float(v[0]), float(v[1])


def _hemisphere(rng: np.random.Generator, axis: np.ndarray) -> np.ndarray:
    """A unit vector uniform on the hemisphere around ``axis`` (unit)."""
    v = rng.normal(size=3)
    v /= np.linalg.norm(v)
    return v if v @ axis >= 0 else -v


def sample_lighting(rng: np.random.Generator, cfg, t_m2c=None) -> Lighting:
    """Random lighting from ``cfg`` (:class:`datagen.config.pipeline.LightingConfig`).

    ambient ~ U(cfg.ambient); the number of lights ~ U{cfg.num_lights} (inclusive); each light comes from a
    random direction on the hemisphere facing the camera (around -t_m2c, or -z without ``t_m2c``); its
    colour from a temperature ~ U(cfg.temperature_k). With probability cfg.point_fraction (and only when
    ``t_m2c`` (3,) mm is given) it is a point light at the object's centre + r * direction, r ~ U(0.5, 1) *
    |t_m2c|, whose irradiance at the object centre is ~ U(cfg.point_intensity); otherwise a directional light
    of irradiance ~ U(cfg.intensity). Each light's irradiance is divided by the number of lights, so the total
    stays in the configured range whatever the count.
    """
    # the ranges were checked when cfg was built (datagen.config.pipeline.LightingConfig)
    amb, (n_lo, n_hi), e_dir, e_pt, temp = (_pair(v) for v in (cfg.ambient, cfg.num_lights, cfg.intensity,
                                                                cfg.point_intensity, cfg.temperature_k))
    axis = np.array([0.0, 0.0, -1.0])
    t = None
    if t_m2c is not None:
        t = np.asarray(t_m2c, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(t)) or np.linalg.norm(t) == 0:
            raise ValueError(f"sample_lighting: t_m2c must be a finite non-zero (3,) mm vector, got {t_m2c!r}")
        axis = -t / np.linalg.norm(t)
    ambient = float(rng.uniform(*amb))
    n = int(rng.integers(int(n_lo), int(n_hi) + 1))
    lights = []
    for _ in range(n):
        towards = _hemisphere(rng, axis)      # from the object towards the light
        temperature = float(rng.uniform(*temp))
        color = kelvin_to_rgb(temperature)
        if t is not None and rng.random() < cfg.point_fraction:
            r = float(np.linalg.norm(t) * rng.uniform(0.5, 1.0))
            irradiance = float(rng.uniform(*e_pt)) / n
            lights.append(Light("point", irradiance * r * r, position=t + r * towards, color=color,
                                temperature_k=temperature))
        else:
            irradiance = float(rng.uniform(*e_dir)) / n
            lights.append(Light("directional", irradiance, direction=-towards, color=color,
                                temperature_k=temperature))
    return Lighting(ambient=ambient, lights=lights)


def sample_material(rng: np.random.Generator, cfg) -> dict:
    """Random material factors from ``cfg`` (:class:`datagen.config.pipeline.MaterialConfig`):
    ``{"metallic": float 0..1, "roughness": float 0..1, "color_gain": float}`` (gain multiplies the base
    colour, texture or vertex colours)."""
    out = {}
    for key in ("metallic", "roughness", "color_gain"):
        lo, hi = _pair(getattr(cfg, key))          # checked when cfg was built (MaterialConfig)
        out[key] = float(rng.uniform(lo, hi))
    return out

