"""Airway configuration, reference tables and the named anatomies.

Owns the frozen ``AirwayConfig`` (validated once, at construction), the
reference tables of Weibel's symmetric model (Weibel 1963, Morphometry of the
Human Lung) and Horsfield's asymmetric one, the lobe labels and the named
cases. Knows nothing of SDFs, robots or rendering.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os

from jaxbroncho.checks import check_number

# Lobe labels. CENTRAL covers trachea, main bronchi and bronchus intermedius.
CENTRAL, RUL, RML, RLL, LUL, LLL = range(6)
LOBE_NAMES = ("central", "RUL", "RML", "RLL", "LUL", "LLL")
LOBES = LOBE_NAMES[1:]

# Weibel symmetric model: lumen diameter by generation, metres (the generator's
# branch lengths are templates and a space-filling rule, see generator.py).
WEIBEL_DIAMETER = (18.0e-3, 12.2e-3, 8.3e-3, 5.6e-3, 4.5e-3, 3.5e-3, 2.8e-3, 2.3e-3, 1.86e-3)
# Horsfield asymmetric model: branching angle (daughter to parent), degrees.
HORSFIELD_ANGLE_DEG = (0.0, 36.0, 35.0, 28.0, 35.0, 39.0, 34.0)

MAX_SUPPORTED_GENERATION = 10


def weibel_diameter(gen: int) -> float:
    """Weibel diameter for a generation (metres), extrapolated by Murray's law past 8."""
    if gen < len(WEIBEL_DIAMETER):
        return WEIBEL_DIAMETER[gen]
    return WEIBEL_DIAMETER[-1] * 2.0 ** (-(gen - len(WEIBEL_DIAMETER) + 1) / 3.0)


def horsfield_angle(gen: int) -> float:
    """Mean daughter-to-parent branching angle for a generation, radians."""
    g = min(max(gen, 1), len(HORSFIELD_ANGLE_DEG) - 1)
    return math.radians(HORSFIELD_ANGLE_DEG[g])


@dataclasses.dataclass(frozen=True)
class AirwayConfig:
    """Parameters of one procedural airway tree and its baked SDF.

    Attributes (units in brackets):
      name: label used in reports and caches.
      seed: random seed; each seed gives a different anatomy.
      max_generation: deepest generation grown (trachea is 0) [3, 10].
      size_scale: overall scale of the lung and all lengths [0.5, 1.5].
      diameter_scale: extra scale on lumen diameters [0.5, 1.5].
      angle_jitter_deg: random perturbation of branch directions [deg, 0-30].
      tortuosity_deg: mean total bend of a branch along its length [deg, 0-60].
      upper_tortuosity_deg: extra bend in the upper lobes (RUL, LUL) [deg, 0-60].
      upper_lift_deg: extra upward tilt of the upper-lobe bronchi [deg, -20-40].
      points_per_branch: centerline samples per branch [2, 16].
      taper: fractional radius decrease along a branch [0, 0.3].
      blend: smooth-union radius as a fraction of the branch radius [0.1, 1].
      cloud_points: territory points per lung for space filling [500, 100000].
      grid_spacing: SDF grid sample spacing [m, 5e-5 - 5e-4].
      grid_band: accurate SDF band outside the wall [m, 1e-3 - 2e-2].
      max_grid_bytes: refuse to bake grids larger than this [bytes].
      source: for an imported airway, the file it came from: a case file
        (``.npz``, made by ``python -m jaxbroncho.airways.load``), which
        ``build_airway`` loads instead of growing a tree, or the label map or
        mesh of an import not saved yet; empty for a generated tree. The
        growth fields are unused when it is set.
    """

    name: str = "default"
    seed: int = 0
    max_generation: int = 8
    size_scale: float = 1.0
    diameter_scale: float = 1.0
    angle_jitter_deg: float = 6.0
    tortuosity_deg: float = 8.0
    upper_tortuosity_deg: float = 0.0
    upper_lift_deg: float = 0.0
    points_per_branch: int = 4
    taper: float = 0.05
    blend: float = 0.6
    cloud_points: int = 12000
    grid_spacing: float = 0.25e-3
    grid_band: float = 5e-3
    max_grid_bytes: int = 3 * 2**30
    source: str = ""

    def __post_init__(self):
        c = "AirwayConfig"
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"AirwayConfig.name must be a non-empty string, got {self.name!r}")
        if not isinstance(self.source, str):
            raise ValueError(f"AirwayConfig.source must be a path string, got {self.source!r}")
        check_number(c, "seed", self.seed, 0, 2**31 - 1, integer=True)
        check_number(c, "max_generation", self.max_generation, 3, MAX_SUPPORTED_GENERATION,
                     integer=True)
        check_number(c, "size_scale", self.size_scale, 0.5, 1.5)
        check_number(c, "diameter_scale", self.diameter_scale, 0.5, 1.5)
        check_number(c, "angle_jitter_deg", self.angle_jitter_deg, 0.0, 30.0)
        check_number(c, "tortuosity_deg", self.tortuosity_deg, 0.0, 60.0)
        check_number(c, "upper_tortuosity_deg", self.upper_tortuosity_deg, 0.0, 60.0)
        check_number(c, "upper_lift_deg", self.upper_lift_deg, -20.0, 40.0)
        check_number(c, "points_per_branch", self.points_per_branch, 2, 16, integer=True)
        check_number(c, "taper", self.taper, 0.0, 0.3)
        check_number(c, "blend", self.blend, 0.1, 1.0)
        check_number(c, "cloud_points", self.cloud_points, 500, 100000, integer=True)
        check_number(c, "grid_spacing", self.grid_spacing, 5e-5, 5e-4)
        check_number(c, "grid_band", self.grid_band, 1e-3, 2e-2)
        check_number(c, "max_grid_bytes", self.max_grid_bytes, 2**20, 2**40, integer=True)

    def replace(self, **changes) -> AirwayConfig:
        return dataclasses.replace(self, **changes)


# The named anatomies. ``default`` carries the paper's tasks; case1-3 stand in
# for the EXACT'09 transfer cases (which may not be redistributed) and differ in
# size and shape.
CASES: dict[str, AirwayConfig] = {
    "default": AirwayConfig(name="default", seed=0),
    "case1": AirwayConfig(name="case1", seed=101, size_scale=0.9, diameter_scale=0.92),
    "case2": AirwayConfig(
        name="case2", seed=202, size_scale=1.1, diameter_scale=1.05, angle_jitter_deg=9.0
    ),
    "case3": AirwayConfig(
        name="case3", seed=303, upper_tortuosity_deg=25.0, upper_lift_deg=12.0, tortuosity_deg=12.0
    ),
}


CASE_SUFFIX = ".npz"
CASE_FORMAT = "jaxbroncho-airway-case"


def is_case_file(name: str) -> bool:
    """Whether a ``--case`` value names an imported case file rather than a named case."""
    return isinstance(name, str) and name.lower().endswith(CASE_SUFFIX)


def case_file_meta(path: str) -> dict:
    """The metadata of an imported case file (reads only its small ``meta`` entry).

    Raises:
      ValueError: a missing file, or one that is not a jaxbroncho case file.
    """
    import numpy as np

    if not os.path.isfile(path):
        raise ValueError(f"airway case file {path!r} does not exist")
    hint = "make one with: python -m jaxbroncho.airways.load MASK_OR_MESH --out CASE.npz"
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"])) if "meta" in z.files else {}
    except (OSError, ValueError) as err:
        raise ValueError(f"airway case file {path!r} cannot be read ({err}); {hint}") from None
    if meta.get("format") != CASE_FORMAT:
        raise ValueError(f"{path!r} is not a jaxbroncho airway case file; {hint}")
    return meta


def get_case(name: str, **overrides) -> AirwayConfig:
    """The config of a named anatomy, optionally with fields overridden.

    ``name`` may also be the path of an imported case file (``.npz``): its
    config then has ``source`` set to the file's absolute path, and nothing
    can be overridden (an imported tree is not grown).
    """
    if is_case_file(name):
        if overrides:
            raise ValueError(
                f"airway case {name!r} is imported: its tree is not grown, so "
                f"{', '.join(sorted(overrides))} cannot be overridden")
        meta = case_file_meta(name)
        return AirwayConfig(**meta["config"], source=os.path.abspath(name))
    if name not in CASES:
        raise ValueError(
            f"unknown airway case {name!r}; known cases: {', '.join(CASES)}, or the path of "
            "an imported case file (.npz)")
    return CASES[name].replace(**overrides) if overrides else CASES[name]
