"""datagen.render.lighting: black-body colours, the Light record's checks, and the seeded sampling of lights and
materials from their configured ranges (camera frame, OpenCV axes: z forward)."""
import numpy as np
import pytest

from datagen.config.pipeline import LightingConfig, MaterialConfig
from datagen.render.lighting import (
    DEFAULT_MATERIAL,
    Light,
    Lighting,
    default_lighting,
    kelvin_to_rgb,
    sample_lighting,
    sample_material,
)

LUM = np.array([0.2126, 0.7152, 0.0722])


def test_kelvin_to_rgb_known_values():
    # Tanner Helland's fit, by hand: 2000 K -> sRGB (255, 136.9, 13.9); 10000 K -> (201.7, 218.1, 255); then
    # decoded to linear light and divided by the Rec. 709 luminance
    assert kelvin_to_rgb(2000.0) == pytest.approx([2.55458169, 0.63771338, 0.01112636], rel=1e-6)
    assert kelvin_to_rgb(10000.0) == pytest.approx([0.84199671, 1.00352771, 1.43031136], rel=1e-6)
    assert kelvin_to_rgb(1900.0)[2] == 0.0 and kelvin_to_rgb(2100.0)[2] > 0.0     # no blue below 1900 K
    white = kelvin_to_rgb(6600.0)             # about white: sRGB (255, 255 clipped, 252.5)
    assert white[0] == white[1] and white == pytest.approx([1.0, 1.0, 1.0], abs=0.025)
    assert np.array_equal(kelvin_to_rgb(300.0), kelvin_to_rgb(1000.0))            # clipped to 1000..40000 K
    assert np.array_equal(kelvin_to_rgb(1e6), kelvin_to_rgb(40000.0))
    temps = np.linspace(1000.0, 40000.0, 80)
    rgb = np.array([kelvin_to_rgb(t) for t in temps])
    assert np.allclose(rgb @ LUM, 1.0, atol=1e-12) and np.all(rgb >= 0)
    assert np.all(np.diff(rgb[:, 2] / rgb[:, 0]) >= 0)                             # bluer as it gets hotter


def test_light_checks_and_normalises():
    d = Light("directional", 2.0, direction=[3.0, 4.0, 0.0], color=[[0.5], [1.0], [2.0]])
    assert np.allclose(d.direction, [0.6, 0.8, 0.0]) and d.color.shape == (3,)
    p = Light("point", 1e5, position=(1, 2, 3))
    assert p.position.dtype == np.float64 and np.array_equal(p.position, [1.0, 2.0, 3.0])
    assert np.array_equal(p.color, np.ones(3))
    for kw in [dict(kind="spot", intensity=1.0, direction=[0, 0, 1]),
               dict(kind="directional", intensity=-1.0, direction=[0, 0, 1]),
               dict(kind="directional", intensity=float("nan"), direction=[0, 0, 1]),
               dict(kind="directional", intensity=1.0),
               dict(kind="directional", intensity=1.0, direction=[0, 0, 0]),
               dict(kind="directional", intensity=1.0, direction=[0, np.inf, 1]),
               dict(kind="point", intensity=1.0),
               dict(kind="point", intensity=1.0, position=[0, np.nan, 1])]:
        with pytest.raises(ValueError):
            Light(**kw)


def test_default_lighting_and_material():
    lt = default_lighting()
    assert isinstance(lt, Lighting) and lt.ambient == 0.35 and len(lt.lights) == 1
    (light,) = lt.lights
    assert light.kind == "directional" and light.intensity == 2.5
    assert np.allclose(light.direction, np.array([0.3, 0.4, 1.0]) / np.sqrt(1.25))
    assert DEFAULT_MATERIAL == {"metallic": 0.0, "roughness": 0.7, "color_gain": 1.0}


def _irradiance(light: Light, t: np.ndarray) -> float:
    """The irradiance at the object centre: directional lights give their intensity, a point light
    intensity / d**2 at distance d mm."""
    if light.kind == "directional":
        return light.intensity
    return light.intensity / float(np.sum((light.position - t) ** 2))


def _as_tuple(lt: Lighting):
    return (lt.ambient, [(x.kind, x.intensity, None if x.direction is None else tuple(x.direction),
                          None if x.position is None else tuple(x.position), tuple(x.color), x.temperature_k)
                         for x in lt.lights])


def test_sampled_lighting_is_seeded_and_its_total_irradiance_is_in_range():
    cfg = LightingConfig(ambient=[0.1, 0.3], num_lights=[1, 3], intensity=[2.0, 4.0],
                         point_intensity=[5.0, 6.0], temperature_k=[3500.0, 6000.0], point_fraction=0.5)
    t = np.array([-40.0, 25.0, 600.0])
    seen_n, seen_kind = set(), set()
    for seed in range(60):
        a = sample_lighting(np.random.default_rng(seed), cfg, t)
        assert _as_tuple(a) == _as_tuple(sample_lighting(np.random.default_rng(seed), cfg, t))
        assert 0.1 <= a.ambient <= 0.3 and 1 <= len(a.lights) <= 3
        seen_n.add(len(a.lights))
        kinds = {x.kind for x in a.lights}
        seen_kind |= kinds
        if len(kinds) == 1:            # the per-light share keeps the sum within the configured range
            lo, hi = (2.0, 4.0) if kinds == {"directional"} else (5.0, 6.0)
            assert lo - 1e-9 <= sum(_irradiance(x, t) for x in a.lights) <= hi + 1e-9
        for x in a.lights:
            assert 3500.0 <= x.temperature_k <= 6000.0
            assert np.allclose(x.color, kelvin_to_rgb(x.temperature_k))
    assert seen_n == {1, 2, 3} and seen_kind == {"directional", "point"}
    assert _as_tuple(sample_lighting(np.random.default_rng(0), cfg, t)) != \
        _as_tuple(sample_lighting(np.random.default_rng(1), cfg, t))


def test_point_fraction_and_the_hemisphere_facing_the_camera():
    t = np.array([30.0, -10.0, 500.0])
    to_camera = -t / np.linalg.norm(t)
    points = LightingConfig(num_lights=[4, 4], point_fraction=1.0, point_intensity=[3.0, 3.0])
    for seed in range(20):
        lt = sample_lighting(np.random.default_rng(seed), points, t)
        assert len(lt.lights) == 4 and all(x.kind == "point" for x in lt.lights)
        for x in lt.lights:
            off = x.position - t
            assert 0.5 * np.linalg.norm(t) - 1e-9 <= np.linalg.norm(off) <= np.linalg.norm(t) + 1e-9
            assert off @ to_camera >= 0                                  # on the camera's side of the object
            assert _irradiance(x, t) == pytest.approx(3.0 / 4)
    directional = LightingConfig(num_lights=[2, 2], point_fraction=0.0, intensity=[1.0, 1.0])
    for seed in range(20):
        lt = sample_lighting(np.random.default_rng(seed), directional, t)
        assert [x.kind for x in lt.lights] == ["directional"] * 2
        assert all(x.direction @ to_camera <= 0 and x.intensity == pytest.approx(0.5) for x in lt.lights)
    # without the object's position: directional only, lit from the camera's half space (travelling to +z)
    for seed in range(20):
        lt = sample_lighting(np.random.default_rng(seed), points)
        assert all(x.kind == "directional" and x.direction[2] >= 0 for x in lt.lights)
    fixed = LightingConfig(ambient=[0.25, 0.25], num_lights=[0, 0])
    assert _as_tuple(sample_lighting(np.random.default_rng(3), fixed, t)) == (0.25, [])
    for bad in ([0.0, 0.0, 0.0], [0.0, np.nan, 1.0]):
        with pytest.raises(ValueError, match="t_m2c"):
            sample_lighting(np.random.default_rng(0), points, bad)


def test_sampled_material_is_seeded_and_fills_its_ranges():
    cfg = MaterialConfig(metallic=[0.1, 0.3], roughness=[0.5, 0.5], color_gain=[0.6, 1.4])
    draws = [sample_material(np.random.default_rng(s), cfg) for s in range(300)]
    assert all(set(m) == {"metallic", "roughness", "color_gain"} for m in draws)
    assert draws[7] == sample_material(np.random.default_rng(7), cfg) and draws[7] != draws[8]
    met = np.array([m["metallic"] for m in draws])
    gain = np.array([m["color_gain"] for m in draws])
    assert all(m["roughness"] == 0.5 for m in draws)
    assert met.min() >= 0.1 and met.max() <= 0.3 and met.max() - met.min() > 0.18
    assert gain.min() >= 0.6 and gain.max() <= 1.4 and gain.max() - gain.min() > 0.72
