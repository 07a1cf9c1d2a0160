"""Materials, solid textures and shading of the synthetic scenes.

A :class:`Material` is a base colour, an accent colour and a procedural pattern evaluated on the
hit point in the object's own box frame (a *solid* texture: continuous across an object's parts,
fixed to the object whatever its pose). Patterns: ``plain``, ``wood`` (grain), ``stripes``,
``checker``, ``sines`` (smooth blotches), ``planks`` (floor boards), ``tiles`` (grout lines) and
``books`` (spines of random colours).

Shape twins (see :mod:`mtc.data.synth.objects`) differ *only* here:

* ``table``: wooden tops and legs (oak, honey, walnut, cherry) with grain;
  ``desk``: laminate tops (white, greys, black, blue-grey; plain or faintly mottled) on metal legs.
* ``dresser``: painted carcass and drawers (white, cream, pale grey, sage, light blue);
  ``night_stand``: dark wood (walnut, mahogany, dark oak, cherry) with grain.

Their depth-sensor behaviour is identical (the ``reflective`` flags match slot by slot), so the
point clouds of twins are indistinguishable in distribution. Per-instance colour jitter, random
lighting, exposure and white balance keep the colours from being a trivial give-away.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

PATTERNS = ("plain", "wood", "stripes", "checker", "sines", "planks", "tiles", "books")


@dataclass(frozen=True)
class Material:
    """``colour``/``accent``: RGB in [0, 1]; ``scale``: pattern period (metres); ``axis``: the
    box-frame axis a directional pattern runs along; ``reflective``: the depth sensor often gets
    no return (glossy ceramic, metal); ``emissive``: unshaded (a window's daylight); ``no_return``:
    the sensor never measures it (glass)."""

    colour: np.ndarray
    accent: np.ndarray
    pattern: str = "plain"
    scale: float = 0.1
    axis: int = 0
    contrast: float = 0.3
    phase: np.ndarray = field(default_factory=lambda: np.zeros(3))
    reflective: bool = False
    emissive: bool = False
    no_return: bool = False

    @property
    def uniform(self) -> bool:
        """True when the texture is the base colour everywhere (no per-pixel work needed)."""
        return self.pattern != "books" and (self.pattern == "plain" or self.contrast == 0)


@dataclass(frozen=True)
class MaterialSpec:
    """A family of materials: patterns and base colours (0-255) to choose from."""

    patterns: tuple[str, ...]
    colours: tuple[tuple[int, int, int], ...]
    scale: tuple[float, float] = (0.05, 0.15)
    contrast: tuple[float, float] = (0.15, 0.4)
    accent: str = "darker"   # "darker", "lighter" or "random"
    reflective: bool = False


WOODS_LIGHT = ((196, 154, 108), (214, 176, 120), (181, 136, 84), (205, 165, 110))
WOODS_DARK = ((110, 70, 40), (92, 51, 33), (128, 78, 48), (75, 48, 30))
WOODS = WOODS_LIGHT + WOODS_DARK
FABRICS = ((128, 128, 128), (64, 64, 72), (40, 52, 96), (196, 180, 150), (120, 40, 40),
           (60, 96, 60), (150, 110, 80), (170, 170, 180))
PAINTS = ((236, 234, 226), (238, 226, 200), (200, 200, 196), (176, 196, 170), (186, 206, 224))
METALS = ((190, 190, 195), (40, 40, 42), (170, 140, 70))
CERAMICS = ((245, 245, 242), (236, 232, 220), (225, 228, 232))
BEDDING = ((240, 240, 236), (238, 228, 206), (176, 200, 226), (230, 190, 200), (196, 186, 220), (180, 200, 176))

_WOOD = MaterialSpec(("wood",), WOODS, scale=(0.05, 0.15), contrast=(0.25, 0.45))
_FABRIC = MaterialSpec(("plain", "checker", "sines"), FABRICS, scale=(0.02, 0.08), contrast=(0.1, 0.3))
_METAL = MaterialSpec(("plain",), METALS, contrast=(0.0, 0.0), reflective=True)

STYLES: dict[str, dict[str, MaterialSpec]] = {
    "bed": {"main": MaterialSpec(("wood", "plain"), WOODS + ((60, 60, 64),), scale=(0.05, 0.15)),
            "second": MaterialSpec(("plain", "stripes", "checker"), BEDDING, scale=(0.05, 0.2),
                                   contrast=(0.1, 0.35), accent="random"),
            "third": MaterialSpec(("wood", "plain", "sines"), WOODS + FABRICS[:4], scale=(0.05, 0.15))},
    "table": {"main": _WOOD, "second": _WOOD},
    "desk": {"main": MaterialSpec(("plain", "sines"), ((235, 235, 232), (180, 180, 182), (50, 50, 52),
                                                      (120, 124, 130), (150, 165, 180)),
                                  scale=(0.1, 0.3), contrast=(0.0, 0.12)),
             "second": MaterialSpec(("plain",), METALS)},
    "sofa": {"main": _FABRIC, "second": _FABRIC},
    "chair": {"main": MaterialSpec(("wood", "plain"), WOODS + ((30, 30, 30), (235, 235, 235)), scale=(0.05, 0.15)),
              "second": _FABRIC},
    "toilet": {"main": MaterialSpec(("plain",), CERAMICS, contrast=(0.0, 0.0), reflective=True),
               "second": MaterialSpec(("plain",), CERAMICS + ((60, 60, 60),), contrast=(0.0, 0.0), reflective=True)},
    "dresser": {"main": MaterialSpec(("plain", "sines"), PAINTS, scale=(0.2, 0.5), contrast=(0.0, 0.1)),
                "second": MaterialSpec(("plain",), PAINTS, contrast=(0.0, 0.0)),
                "third": _METAL},
    "night_stand": {"main": MaterialSpec(("wood",), WOODS_DARK, scale=(0.05, 0.15), contrast=(0.25, 0.45)),
                    "second": MaterialSpec(("wood",), WOODS_DARK, scale=(0.05, 0.15), contrast=(0.25, 0.45)),
                    "third": _METAL},
    "bookshelf": {"main": MaterialSpec(("wood", "plain"), WOODS_LIGHT + ((240, 240, 240), (35, 35, 35)),
                                       scale=(0.05, 0.15)),
                  "second": MaterialSpec(("plain",), WOODS_LIGHT + ((240, 240, 240),), contrast=(0.0, 0.0)),
                  "books": MaterialSpec(("books",), ((128, 128, 128),), scale=(0.02, 0.05))},
    "bathtub": {"main": MaterialSpec(("plain",), CERAMICS, contrast=(0.0, 0.0), reflective=True),
                "second": MaterialSpec(("plain",), CERAMICS, contrast=(0.0, 0.0), reflective=True)},
    "lamp": {"main": MaterialSpec(("plain", "sines"), ((245, 240, 225), (230, 215, 180), (200, 190, 170)),
                                  scale=(0.1, 0.3), contrast=(0.0, 0.15)),
             "third": _METAL},
    "box": {"main": MaterialSpec(("plain", "sines"), ((180, 140, 95), (165, 125, 85), (200, 170, 130)),
                                 scale=(0.1, 0.3), contrast=(0.05, 0.2)),
            "second": MaterialSpec(("plain", "stripes"), ((180, 140, 95), (165, 125, 85)), scale=(0.05, 0.1))},
    "ottoman": {"main": _FABRIC, "second": _WOOD},
}

ROOM_STYLES = {
    "wall": MaterialSpec(("plain", "sines", "stripes"), PAINTS + ((225, 215, 190), (210, 200, 215)),
                         scale=(0.1, 0.6), contrast=(0.0, 0.12), accent="lighter"),
    "floor": MaterialSpec(("planks", "tiles", "sines", "checker"),
                          WOODS + ((150, 150, 150), (200, 190, 170), (90, 100, 120), (120, 90, 80)),
                          scale=(0.12, 0.45), contrast=(0.1, 0.35)),
    # A glossy floor (polished tiles) the sensor partly misses, as on some real scenes.
    "glossy_floor": MaterialSpec(("tiles", "plain"), ((200, 200, 200), (225, 220, 210), (120, 120, 125)),
                                 scale=(0.3, 0.6), contrast=(0.1, 0.3), reflective=True),
    "ceiling": MaterialSpec(("plain",), ((245, 245, 245), (235, 235, 230)), contrast=(0.0, 0.0)),
    "door": MaterialSpec(("wood", "plain"), WOODS + ((240, 240, 240),), scale=(0.05, 0.15)),
    "picture": MaterialSpec(("sines", "stripes", "checker"), FABRICS + BEDDING, scale=(0.05, 0.2),
                            contrast=(0.4, 0.9), accent="random"),
}


def _jitter(colour: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Per-instance colour jitter: brightness x U[0.85, 1.15], each channel x U[0.94, 1.06]."""
    return np.clip(colour * rng.uniform(0.85, 1.15) * rng.uniform(0.94, 1.06, 3), 0.0, 1.0)


def sample_material(spec: MaterialSpec, rng: np.random.Generator) -> Material:
    colour = _jitter(np.asarray(spec.colours[int(rng.integers(len(spec.colours)))], np.float64) / 255, rng)
    if spec.accent == "darker":
        accent = colour * rng.uniform(0.5, 0.8)
    elif spec.accent == "lighter":
        accent = np.clip(colour * rng.uniform(1.05, 1.25), 0.0, 1.0)
    else:
        accent = rng.uniform(0.1, 0.95, 3)
    return Material(colour=colour, accent=accent, pattern=spec.patterns[int(rng.integers(len(spec.patterns)))],
                    scale=float(rng.uniform(*spec.scale)), axis=int(rng.integers(3)),
                    contrast=float(rng.uniform(*spec.contrast)), phase=rng.uniform(0, 1, 3),
                    reflective=spec.reflective)


def object_materials(classname: str, rng: np.random.Generator) -> dict[str, Material]:
    """One material per slot of ``classname`` (slots absent from its style fall back to "main")."""
    try:
        style = STYLES[classname]
    except KeyError:
        raise ValueError(f"no materials for object class {classname!r}; known: {sorted(STYLES)}") from None
    return {slot: sample_material(spec, rng) for slot, spec in style.items()}


def window_material(rng: np.random.Generator) -> Material:
    sky = np.clip(np.array([0.78, 0.88, 1.0]) * rng.uniform(0.85, 1.0), 0, 1)
    return Material(colour=sky, accent=sky * 0.9, pattern="sines", scale=0.5, contrast=0.1,
                    phase=rng.uniform(0, 1, 3), emissive=True, no_return=True)


def _hash(*cells: np.ndarray) -> np.ndarray:
    """A pseudo-random value in [0, 1) per integer lattice cell, so per-plank or per-book variation
    needs no random state. Integer arithmetic (a SplitMix64 finaliser) is exact on every machine."""
    key = np.zeros(np.shape(cells[0]), dtype=np.uint64)
    with np.errstate(over="ignore"):
        for prime, cell in zip((0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9), cells):
            key ^= np.asarray(cell).astype(np.int64).astype(np.uint64) * np.uint64(prime)
        key ^= key >> np.uint64(30)
        key *= np.uint64(0xBF58476D1CE4E5B9)
        key ^= key >> np.uint64(27)
        key *= np.uint64(0x94D049BB133111EB)
        key ^= key >> np.uint64(31)
    return (key >> np.uint64(40)).astype(np.float32) / np.float32(1 << 24)


def texture(material: Material, local: np.ndarray) -> np.ndarray:
    """Albedo (n, 3) float32 of ``material`` at (n, 3) box-frame points ``local`` (metres)."""
    local = np.asarray(local, dtype=np.float32)
    colour, accent = material.colour.astype(np.float32), material.accent.astype(np.float32)
    pattern = material.pattern
    if pattern == "books":
        cell = np.floor(local[:, 1] / np.float32(material.scale) + np.float32(material.phase[0] * 13))
        hue, sat, val = _hash(cell), _hash(cell, 1), _hash(cell, 2)
        return _hsv_to_rgb(hue, 0.35 + 0.5 * sat, 0.3 + 0.6 * val)
    if material.uniform:
        return np.broadcast_to(colour, (len(local), 3)).copy()
    q = local / np.float32(material.scale) + (material.phase * 7.0).astype(np.float32)
    k = material.axis
    i, j = (k + 1) % 3, (k + 2) % 3
    two_pi = np.float32(2 * np.pi)
    if pattern == "wood":
        # Grain lines run along `axis`; rings are wavy across it.
        rings = q[:, i] + 0.6 * q[:, j] + 0.4 * np.sin(q[:, k] * np.float32(0.35) + np.float32(5 * material.phase[1]))
        value = (0.5 + 0.5 * np.sin(two_pi * rings)) ** 3
    elif pattern == "stripes":
        value = np.mod(np.floor(q[:, k]), 2)
    elif pattern == "checker":
        value = np.mod(np.floor(q).sum(1), 2)
    elif pattern == "sines":
        value = (np.sin(two_pi * 0.7 * q[:, 0] + 1.3 * np.sin(q[:, 2]))
                 + np.sin(two_pi * (0.6 * q[:, 1] + 0.4 * q[:, 2]) + np.float32(material.phase[2] * 6))
                 + np.sin(two_pi * (0.5 * q[:, 0] - 0.8 * q[:, 1]))) / 6 + 0.5
    elif pattern == "planks":
        plank = np.floor(q[:, i])
        grain = (0.5 + 0.5 * np.sin(two_pi * (q[:, i] * 9 + 0.3 * np.sin(q[:, k] * 2)))) ** 3
        value = 0.65 * _hash(plank, np.floor(q[:, k] / 6 + _hash(plank) * 3)) + 0.35 * grain
    elif pattern == "tiles":
        frac = np.abs(q - np.rint(q))
        value = (np.minimum(frac[:, i], frac[:, k]) < 0.04).astype(np.float32)
    else:
        raise ValueError(f"unknown texture pattern {pattern!r}; expected one of {PATTERNS}")
    weight = (np.float32(material.contrast) * value.astype(np.float32))[:, None]
    return colour + (accent - colour) * weight


def _hsv_to_rgb(hue: np.ndarray, sat: np.ndarray, val: np.ndarray) -> np.ndarray:
    """Vectorised HSV -> RGB, all in [0, 1]."""
    sector = np.floor(hue * 6).astype(np.int64) % 6
    f = hue * 6 - np.floor(hue * 6)
    p, q, t = val * (1 - sat), val * (1 - f * sat), val * (1 - (1 - f) * sat)
    table = np.stack([np.stack(c, -1) for c in ((val, t, p), (q, val, p), (p, val, t),
                                                  (p, q, val), (t, p, val), (val, p, q))], 0)
    return table[sector, np.arange(len(hue))].astype(np.float32)


@dataclass(frozen=True)
class Lighting:
    """Ambient + one directional key light + a camera-mounted fill, tinted and exposed."""

    direction: np.ndarray   # unit vector towards the key light (upright frame)
    ambient: float
    key: float
    fill: float
    tint: np.ndarray        # per-channel white balance
    exposure: float
    vignetting: float
    noise: float            # std of per-pixel image noise, [0, 1] units

    @classmethod
    def sample(cls, rng: np.random.Generator) -> "Lighting":
        azimuth, elevation = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(30, 80))
        direction = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                              np.sin(elevation)])
        warmth = rng.uniform(-0.08, 0.12)
        return cls(direction=direction, ambient=rng.uniform(0.3, 0.5), key=rng.uniform(0.35, 0.7),
                   fill=rng.uniform(0.0, 0.25), tint=np.array([1 + warmth, 1.0, 1 - warmth]),
                   exposure=rng.uniform(0.85, 1.15), vignetting=rng.uniform(0.0, 0.3),
                   noise=rng.uniform(0.004, 0.015))

    def shade(self, normal_dot_light: np.ndarray, cos_incidence: np.ndarray) -> np.ndarray:
        """Brightness factor from the cosine between (camera-facing) normal and :attr:`direction`
        and the |cosine| between normal and viewing ray, both (...,)."""
        lambert = np.clip(normal_dot_light, 0.0, None)
        return (self.ambient + self.key * lambert + self.fill * cos_incidence).astype(np.float32)
