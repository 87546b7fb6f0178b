"""Workpiece profiles: the excess material h(x, y) over the desired surface z = 0.

Citations [1]–[5] are the numbered references of docs/design.md (References).

Process frame (docs/design.md §3): y is the feed direction, x runs across the cut over
``[-width/2, width/2]`` (the tool axis lies along x), z is the outward normal. A profile
gives the height of the *unmachined* surface above the desired surface, in mm.

The four validation profiles of the thesis ([1], Fig. 6.5) — straight, ramped,
trapezoidal, sinusoidal — plus the rough-edge burr models of [2] ch. IV
(random-height sinusoidal burrs eq. 4.1, large upset burrs Fig. 4.4, scallops Fig. 4.5).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lfd_deburr._validation import nonnegative_float, positive_float
from lfd_deburr.errors import InputError

__all__ = [
    "Profile",
    "straight",
    "ramped",
    "trapezoidal",
    "sinusoidal",
    "random_burrs",
    "large_upsets",
    "scallops",
    "PROFILES",
    "make_profile",
]


@dataclass(frozen=True)
class Profile:
    """Excess material over the desired surface, sampled on a fine grid along y.

    The height is stored as samples ``heights`` (mm) at ``ys`` (mm) and interpolated
    linearly; it does not vary across x (every source profile is an extrusion across the
    cut). Build one with the factory functions of this module.

    Attributes
    ----------
    name : str
        Profile kind, e.g. ``"straight"``.
    depth : float
        Maximum excess height h0 (mm); the "450 µm" of "straight 450 µm".
    length : float
        Length of the workpiece along the feed y (mm); material spans ``[0, length]``.
    width : float
        Width across the cut (mm); material spans ``x ∈ [-width/2, width/2]``.
    ys : numpy.ndarray, shape (m,)
        Increasing sample positions along y (mm), from 0 to ``length``.
    heights : numpy.ndarray, shape (m,)
        Excess height at ``ys`` (mm), >= 0.
    params : dict
        The generating parameters (for manifests), JSON-serialisable.
    """

    name: str
    depth: float
    length: float
    width: float
    ys: np.ndarray = field(repr=False)
    heights: np.ndarray = field(repr=False)
    params: dict = field(default_factory=dict)

    def height(self, y) -> np.ndarray:
        """Excess height h(y) (mm) at feed positions ``y`` (mm), any shape.

        Outside ``[0, length]`` there is no material: the height is ``-inf`` so the tool
        never engages there (an air cut).
        """
        y = np.asarray(y, dtype=float)
        h = np.interp(y, self.ys, self.heights)
        return np.where((y < 0.0) | (y > self.length), -np.inf, h)

    def surface(self, x, y) -> np.ndarray:
        """Unmachined surface height z (mm) at ``(x, y)`` (mm), broadcast together.

        ``-inf`` outside the workpiece (|x| > width/2 or y outside ``[0, length]``).
        """
        x = np.asarray(x, dtype=float)
        h = self.height(y)
        return np.where(np.abs(x) > self.width / 2.0 + 1e-12, -np.inf, h + 0.0 * x)


def _geometry(depth, length, width) -> tuple[float, float, float]:
    depth = nonnegative_float(depth, "depth")
    length = positive_float(length, "length")
    width = positive_float(width, "width")
    return depth, length, width


def _grid(length: float, resolution: float = 0.01) -> np.ndarray:
    """Sample positions along y every ``resolution`` mm (fine against the 2 µm/cycle feed
    only matters for the burr models; the smooth profiles are exact under interpolation)."""
    n = max(2, int(round(length / resolution)) + 1)
    return np.linspace(0.0, length, n)


def straight(depth: float = 0.45, length: float = 40.0, width: float = 8.0) -> Profile:
    """Constant excess h(y) = h0 (Fig. 6.5a).

    Parameters
    ----------
    depth : float
        h0 (mm), >= 0.
    length, width : float
        Workpiece size along y and across x (mm), > 0.
    """
    depth, length, width = _geometry(depth, length, width)
    ys = np.array([0.0, length])
    return Profile(
        "straight",
        depth,
        length,
        width,
        ys,
        np.full(2, depth),
        {"depth": depth, "length": length, "width": width},
    )


def ramped(
    depth: float = 0.45, length: float = 40.0, width: float = 8.0, start_depth: float = 0.0
) -> Profile:
    """Linear ramp from ``start_depth`` at y = 0 to h0 at y = length (Fig. 6.5b).

    The calibration run of thesis §6.1 is such a ramp (initial height h1, final h2): it
    sweeps the force over a range, which is what training needs.

    Parameters
    ----------
    depth : float
        Final height h0 = h2 (mm), >= 0.
    length, width : float
        Workpiece size (mm), > 0.
    start_depth : float
        Initial height h1 (mm), >= 0.
    """
    depth, length, width = _geometry(depth, length, width)
    start_depth = nonnegative_float(start_depth, "start_depth")
    ys = np.array([0.0, length])
    return Profile(
        "ramped",
        max(depth, start_depth),
        length,
        width,
        ys,
        np.array([start_depth, depth]),
        {"depth": depth, "length": length, "width": width, "start_depth": start_depth},
    )


def trapezoidal(
    depth: float = 0.45, length: float = 40.0, width: float = 8.0, rise_fraction: float = 1.0 / 3.0
) -> Profile:
    """Rise from 0 to h0, plateau, fall back to 0 (Fig. 6.5c: "a mixture of the first two").

    Parameters
    ----------
    depth : float
        Plateau height h0 (mm), >= 0.
    length, width : float
        Workpiece size (mm), > 0.
    rise_fraction : float
        Fraction of the length taken by each of the rising and falling flanks, in (0, 0.5].
    """
    depth, length, width = _geometry(depth, length, width)
    rise_fraction = positive_float(rise_fraction, "rise_fraction")
    if rise_fraction > 0.5:
        raise InputError("rise_fraction", f"must be <= 0.5, got {rise_fraction}")
    a = rise_fraction * length
    ys = np.array([0.0, a, length - a, length])
    return Profile(
        "trapezoidal",
        depth,
        length,
        width,
        ys,
        np.array([0.0, depth, depth, 0.0]),
        {"depth": depth, "length": length, "width": width, "rise_fraction": rise_fraction},
    )


def sinusoidal(
    depth: float = 0.40,
    length: float = 40.0,
    width: float = 8.0,
    period: float = 20.0,
    amplitude: float | None = None,
) -> Profile:
    """h(y) = h0 − A (1 − cos(2π y / period)) (Fig. 6.5d): peaks of h0, valleys of h0 − 2A.

    Parameters
    ----------
    depth : float
        Maximum height h0 (mm), > 0 (the "400 µm" of "sinusoidal 400 µm").
    length, width : float
        Workpiece size (mm), > 0.
    period : float
        Wavelength along y (mm), > 0.
    amplitude : float, optional
        A (mm), 0 <= 2A <= h0; default h0 / 4 (valleys at h0 / 2, so the tool never leaves
        the material and the force sweeps a wide range, the purpose of this profile).
    """
    depth, length, width = _geometry(depth, length, width)
    period = positive_float(period, "period")
    amplitude = depth / 4.0 if amplitude is None else nonnegative_float(amplitude, "amplitude")
    if 2.0 * amplitude > depth:
        raise InputError("amplitude", f"2·amplitude must be <= depth ({depth}), got {amplitude}")
    ys = _grid(length, min(0.01, period / 200.0))
    h = depth - amplitude * (1.0 - np.cos(2.0 * np.pi * ys / period))
    return Profile(
        "sinusoidal",
        depth,
        length,
        width,
        ys,
        h,
        {
            "depth": depth,
            "length": length,
            "width": width,
            "period": period,
            "amplitude": amplitude,
        },
    )


def _burr_train(
    ys: np.ndarray, mean_height: float, frequency: float, rng: np.random.Generator
) -> np.ndarray:
    """Random-height sinusoidal burrs ([2] eq. 4.1): one hump every 1/f_b mm.

    Eq. 4.1 writes ``h_b(rand) sin(2π f_b x_t)`` for ``0 <= x_t <= 0.5 mm`` with
    f_b = 2 burrs/mm, which read literally is a full sine period (a hump and a notch below
    the edge). A burr is material *above* the edge, so each burr here is the positive
    half-wave ``h_b sin(π f_b x_t)`` over its 1/f_b-long cell, with h_b drawn uniformly in
    [0, 2 h_a] so the average burr height is h_a (the source's 0–0.1 mm, h_a = 0.05 mm).
    """
    cell = 1.0 / frequency
    index = np.floor(ys / cell).astype(int)
    heights = rng.uniform(0.0, 2.0 * mean_height, size=int(index.max()) + 1)
    phase = (ys - index * cell) / cell
    return heights[index] * np.sin(np.pi * phase)


def random_burrs(
    depth: float = 0.5,
    length: float = 40.0,
    width: float = 8.0,
    mean_burr_height: float = 0.05,
    burr_frequency: float = 2.0,
    seed: int = 0,
) -> Profile:
    """A smooth edge at h_c plus random-height sinusoidal burrs ([2] eq. 4.1).

    Parameters
    ----------
    depth : float
        Nominal depth of cut h_c (mm), >= 0 (source: 0.5 mm).
    length, width : float
        Workpiece size (mm), > 0.
    mean_burr_height : float
        Average burr height h_a (mm), >= 0 (source: 0.05 mm).
    burr_frequency : float
        f_b, burrs per mm, > 0 (source: 2).
    seed : int
        Seed of the burr heights.
    """
    depth, length, width = _geometry(depth, length, width)
    mean_burr_height = nonnegative_float(mean_burr_height, "mean_burr_height")
    burr_frequency = positive_float(burr_frequency, "burr_frequency")
    ys = _grid(length, min(0.01, 0.05 / burr_frequency))
    rng = np.random.default_rng(seed)
    h = depth + _burr_train(ys, mean_burr_height, burr_frequency, rng)
    return Profile(
        "random_burrs",
        float(h.max()),
        length,
        width,
        ys,
        h,
        {
            "depth": depth,
            "length": length,
            "width": width,
            "mean_burr_height": mean_burr_height,
            "burr_frequency": burr_frequency,
            "seed": seed,
        },
    )


def large_upsets(
    depth: float = 0.4,
    length: float = 90.0,
    width: float = 8.0,
    upset_height: float = 0.6,
    upset_width: float = 20.0,
    upset_gap: float = 10.0,
    n_upsets: int = 3,
    mean_burr_height: float = 0.04,
    burr_frequency: float = 2.0,
    seed: int = 0,
) -> Profile:
    """Rough edge with large step-up/step-down upsets ([2] Fig. 4.4).

    Random-height sinusoidal burrs (h_a = 0.04 mm, 2 burrs/mm) on a base depth of
    0.4 mm, with ``n_upsets`` pulses of +0.6 mm, 20 mm wide, 10 mm apart: the source's
    "step changes in the nominal desired depths of cut from h_c = 0.4 to 1.0 mm, and back".
    The pulses start one gap after y = 0; the default length holds all three.

    Parameters
    ----------
    depth : float
        Base depth of cut (mm), >= 0.
    length, width : float
        Workpiece size (mm), > 0.
    upset_height, upset_width, upset_gap : float
        Pulse height (mm, >= 0), width and spacing along y (mm, > 0).
    n_upsets : int
        Number of pulses (pulses past ``length`` are cut off).
    mean_burr_height, burr_frequency : float
        The superimposed burrs (mm; burrs per mm).
    seed : int
        Seed of the burr heights.
    """
    depth, length, width = _geometry(depth, length, width)
    upset_height = nonnegative_float(upset_height, "upset_height")
    upset_width = positive_float(upset_width, "upset_width")
    upset_gap = positive_float(upset_gap, "upset_gap")
    mean_burr_height = nonnegative_float(mean_burr_height, "mean_burr_height")
    burr_frequency = positive_float(burr_frequency, "burr_frequency")
    if isinstance(n_upsets, bool) or not isinstance(n_upsets, (int, np.integer)) or n_upsets < 0:
        raise InputError("n_upsets", f"must be an integer >= 0, got {n_upsets!r}")
    ys = _grid(length, min(0.01, 0.05 / burr_frequency))
    rng = np.random.default_rng(seed)
    h = depth + _burr_train(ys, mean_burr_height, burr_frequency, rng)
    for k in range(int(n_upsets)):
        start = upset_gap + k * (upset_width + upset_gap)
        h = h + np.where((ys >= start) & (ys < start + upset_width), upset_height, 0.0)
    return Profile(
        "large_upsets",
        float(h.max()),
        length,
        width,
        ys,
        h,
        {
            "depth": depth,
            "length": length,
            "width": width,
            "upset_height": upset_height,
            "upset_width": upset_width,
            "upset_gap": upset_gap,
            "n_upsets": int(n_upsets),
            "mean_burr_height": mean_burr_height,
            "burr_frequency": burr_frequency,
            "seed": seed,
        },
    )


def scallops(
    depth: float = 0.3,
    length: float = 40.0,
    width: float = 8.0,
    ball_diameter: float = 30.0,
    pass_span: float = 5.0,
) -> Profile:
    """The scallop contour a ball-end mill leaves ([2] Fig. 4.5), on a base depth.

    Each pass of a ball of radius R leaves a circular arc; passes ``pass_span`` apart
    leave cusps of height R − sqrt(R² − (span/2)²): 0.21 mm for the source's 30 mm ball
    and 5 mm span (200 scallops per metre). Arcs are lowest at the pass centres, where the
    height is ``depth``.

    Parameters
    ----------
    depth : float
        Height of the scallop bottoms (mm), >= 0.
    length, width : float
        Workpiece size (mm), > 0.
    ball_diameter : float
        Ball-end mill diameter (mm), > ``pass_span``.
    pass_span : float
        Distance between mill passes along y (mm), > 0.
    """
    depth, length, width = _geometry(depth, length, width)
    ball_diameter = positive_float(ball_diameter, "ball_diameter")
    pass_span = positive_float(pass_span, "pass_span")
    if pass_span >= ball_diameter:
        raise InputError("pass_span", f"must be < ball_diameter ({ball_diameter}), got {pass_span}")
    radius = ball_diameter / 2.0
    ys = _grid(length, min(0.01, pass_span / 200.0))
    offset = (ys % pass_span) - pass_span / 2.0  # distance from the nearest pass centre
    h = depth + radius - np.sqrt(radius**2 - offset**2)
    return Profile(
        "scallops",
        float(h.max()),
        length,
        width,
        ys,
        h,
        {
            "depth": depth,
            "length": length,
            "width": width,
            "ball_diameter": ball_diameter,
            "pass_span": pass_span,
        },
    )


#: Profile factories by name (the CLI's ``--profile``).
PROFILES = {
    "straight": straight,
    "ramped": ramped,
    "trapezoidal": trapezoidal,
    "sinusoidal": sinusoidal,
    "random_burrs": random_burrs,
    "large_upsets": large_upsets,
    "scallops": scallops,
}


def make_profile(name: str, **params) -> Profile:
    """Build a profile by name (a key of :data:`PROFILES`) with keyword parameters.

    Raises
    ------
    InputError
        ``field="profile"`` for an unknown name; the parameter's name for a bad value.
    """
    try:
        factory = PROFILES[name]
    except KeyError:
        raise InputError(
            "profile", f"unknown profile {name!r}; choose one of {', '.join(PROFILES)}"
        ) from None
    try:
        return factory(**params)
    except TypeError as exc:  # an unknown keyword
        raise InputError("profile", str(exc)) from None
