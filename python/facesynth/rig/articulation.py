"""Mouth articulation of the virtual rig: continuous parameters, viseme poses, coarticulation.

A :class:`MouthState` holds the continuous mouth parameters the rig's warp understands.
:data:`VISEME_POSES` gives one pose for each of the 17 visemes of the paper's Table 1
(:mod:`facesynth.visemes`). :func:`coarticulate` blends the poses of a phone timeline with
Cohen-Massaro dominance functions (Cohen and Massaro 1993): each phone ``i`` has a target
``T_i`` and a dominance ``D_i(t) = alpha_i exp(-theta_i |t - c_i|^k)`` (with separate
``theta`` before and after its centre ``c_i``), and the mouth at time ``t`` is
``sum_i D_i(t) T_i / sum_i D_i(t)``. Bilabials dominate strongly so that their closure is
reached; ``hh`` and schwa dominate weakly and take their shape from their neighbours.

This is the rig's own model of speech; the synthesis under test never calls it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import astuple, dataclass, fields, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .. import visemes as _visemes

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class MouthState:
    """Continuous mouth parameters.

    Attributes
    ----------
    jaw : float
        Jaw rotation about the hinge near the ears, degrees (0 closed, ~12 wide open).
    opening : float
        Lip parting beyond what the jaw gives, mm (upper lip up, lower lip down).
    spread : float
        0..1: the corners pulled outwards and back (as in "ee").
    rounding : float
        0..1: the corners drawn together, the lips rounded (as in "oo").
    protrusion : float
        0..1: the lips pushed forwards (up to about 8 mm).
    closure : float
        0..1: the lips held together against the jaw (bilabial closure).
    press : float
        0..1: the closed lips pressed together and flattened.
    tuck : float
        0..1: the lower lip raised and drawn back under the upper teeth (f, v).
    tongue_tip : float
        0..1: the tongue tip forwards between the teeth (th).
    """

    jaw: float = 0.0
    opening: float = 0.0
    spread: float = 0.0
    rounding: float = 0.0
    protrusion: float = 0.0
    closure: float = 0.0
    press: float = 0.0
    tuck: float = 0.0
    tongue_tip: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float, np.floating, np.integer)) or not np.isfinite(value):
                raise ValueError(f"MouthState.{f.name}: expected a finite number, got {value!r}")
            object.__setattr__(self, f.name, float(value))
        if not -2.0 <= self.jaw <= 25.0:
            raise ValueError(f"MouthState.jaw: {self.jaw} degrees is outside -2..25")
        if not -2.0 <= self.opening <= 25.0:
            raise ValueError(f"MouthState.opening: {self.opening} mm is outside -2..25")
        for name in ("spread", "rounding", "protrusion", "closure", "press", "tuck", "tongue_tip"):
            if not -0.01 <= getattr(self, name) <= 1.01:
                raise ValueError(f"MouthState.{name}: {getattr(self, name)} is outside 0..1")

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    def to_array(self) -> F64:
        return np.array(astuple(self), dtype=np.float64)

    @classmethod
    def from_array(cls, values: Any) -> MouthState:
        arr = np.asarray(values, dtype=np.float64)
        if arr.shape != (len(fields(cls)),):
            raise ValueError(f"MouthState: expected {len(fields(cls))} values, got shape {arr.shape}")
        clipped = np.clip(arr, [-2, -2, 0, 0, 0, 0, 0, 0, 0], [25, 25, 1, 1, 1, 1, 1, 1, 1])
        return cls(*clipped.tolist())

    def to_dict(self) -> dict[str, float]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def replace(self, **changes: float) -> MouthState:
        return replace(self, **changes)


NEUTRAL = MouthState()

#: One pose per viseme of Table 1 (index = viseme number).
VISEME_POSES: tuple[MouthState, ...] = (
    MouthState(jaw=0.0, opening=0.0),  # 0 silence: relaxed, lips together
    MouthState(jaw=2.0, closure=1.0, press=0.8),  # 1 p b m
    MouthState(jaw=2.5, opening=1.0, tuck=1.0, spread=0.2),  # 2 f v
    MouthState(jaw=4.5, opening=3.0, tongue_tip=1.0, spread=0.15),  # 3 th dh
    MouthState(jaw=4.5, opening=2.2, spread=0.3),  # 4 t d
    MouthState(jaw=6.0, opening=2.6, spread=0.1),  # 5 k g
    MouthState(jaw=3.5, opening=2.8, rounding=0.45, protrusion=1.0),  # 6 ch jh sh
    MouthState(jaw=2.5, opening=1.6, spread=0.65),  # 7 s z
    MouthState(jaw=5.0, opening=2.4, spread=0.2, tongue_tip=0.3),  # 8 n l
    MouthState(jaw=4.0, opening=2.0, rounding=0.6, protrusion=0.5),  # 9 r
    MouthState(jaw=12.0, opening=5.5, spread=0.25),  # 10 aa
    MouthState(jaw=7.0, opening=3.8, spread=0.45),  # 11 eh ax
    MouthState(jaw=3.5, opening=2.8, spread=1.0),  # 12 iy ih
    MouthState(jaw=3.5, opening=2.2, rounding=1.0, protrusion=1.0),  # 13 uw uh
    MouthState(jaw=5.0, opening=2.6, rounding=0.4, protrusion=0.35),  # 14 er
    MouthState(jaw=2.5, opening=1.0, rounding=0.9, protrusion=0.9),  # 15 w
    MouthState(jaw=7.5, opening=4.2, rounding=0.85, protrusion=0.7),  # 16 ow ao
)

#: Small per-phone departures from their viseme's pose (phones of one viseme differ a little).
PHONE_ADJUST: dict[str, dict[str, float]] = {
    "m": {"press": -0.3},
    "b": {"press": 0.1},
    "v": {"tuck": -0.15},
    "dh": {"tongue_tip": -0.2},
    "d": {"jaw": -0.5},
    "g": {"jaw": -0.5},
    "ng": {"jaw": -1.0},
    "jh": {"protrusion": -0.2},
    "zh": {"jaw": -0.5},
    "z": {"spread": -0.1},
    "l": {"tongue_tip": 0.2, "jaw": 0.5},
    "ae": {"spread": 0.25, "jaw": -1.5},
    "ah": {"jaw": -2.5, "opening": -1.0},
    "ay": {"jaw": -1.0},
    "ax": {"jaw": -2.0, "opening": -1.0, "spread": -0.25},
    "ey": {"spread": 0.2, "jaw": -1.0},
    "ih": {"jaw": 0.8, "spread": -0.2},
    "y": {"jaw": -1.0},
    "uh": {"rounding": -0.35, "protrusion": -0.3, "jaw": 1.0},
    "aw": {"jaw": 2.0, "rounding": -0.3},
    "oy": {"jaw": -1.0},
    "ao": {"jaw": 1.0, "rounding": -0.15},
}

#: Dominance per phone class: (alpha, theta before the centre, theta after it, exponent).
#: theta is in 1/s^exponent.
DOMINANCE: dict[str, tuple[float, float, float, float]] = {
    "silence": (0.6, 60.0, 60.0, 1.0),
    "bilabial": (20.0, 55.0, 65.0, 1.0),
    "labiodental": (8.0, 55.0, 65.0, 1.0),
    "dental": (3.0, 60.0, 60.0, 1.0),
    "rounded": (4.0, 25.0, 35.0, 1.0),  # w and the rounded vowels: rounding anticipates
    "consonant": (1.2, 70.0, 70.0, 1.0),
    "vowel": (1.5, 45.0, 45.0, 1.0),
    "weak": (0.15, 90.0, 90.0, 1.0),  # hh and schwa
}


def phone_class(phone: str) -> str:
    key = phone.lower().rstrip("012")
    if key in ("sil", "sp", "pau", ""):
        return "silence"
    if key in ("p", "b", "m"):
        return "bilabial"
    if key in ("f", "v"):
        return "labiodental"
    if key in ("th", "dh"):
        return "dental"
    if key in ("hh", "ax"):
        return "weak"
    if key in ("w", "uw", "ow", "oy", "ao"):
        return "rounded"
    if key in _visemes.VOWELS:
        return "vowel"
    return "consonant"


def phone_target(phone: str, viseme: int) -> MouthState:
    """The mouth target of one phone: its viseme's pose plus the phone's own adjustment."""
    pose = VISEME_POSES[viseme]
    adjust = PHONE_ADJUST.get(phone.lower().rstrip("012"), {})
    if not adjust:
        return pose
    values = pose.to_dict()
    for k, dv in adjust.items():
        values[k] = values[k] + dv
    return MouthState.from_array(np.array([values[n] for n in MouthState.names()]))


def _check_phones(phones: Sequence[Mapping[str, Any]]) -> list[tuple[str, float, float]]:
    if isinstance(phones, (str, bytes)) or not isinstance(phones, Sequence):
        raise ValueError("phones: expected a list of {'phone', 'start', 'end'} entries")
    if len(phones) == 0:
        raise ValueError("phones: the phone timeline is empty")
    out = []
    for i, entry in enumerate(phones):
        try:
            phone, start, end = str(entry["phone"]), float(entry["start"]), float(entry["end"])
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"phones[{i}]: expected {{'phone': str, 'start': s, 'end': s}}, got {entry!r}") from None
        if not (np.isfinite(start) and np.isfinite(end)) or end < start or start < 0:
            raise ValueError(f"phones[{i}]: need 0 <= start <= end (seconds), got {start}..{end}")
        _visemes.phone_viseme(phone)  # raises on an unknown phone
        out.append((phone, start, end))
    return out


def coarticulate(phones: Sequence[Mapping[str, Any]], times: Any) -> F64:
    """Mouth parameters at ``times`` from a phone timeline by dominance blending.

    Parameters
    ----------
    phones : list of dict
        ``[{"phone": "sil", "start": 0.0, "end": 0.2}, ...]`` (ARPAbet, seconds).
    times : array_like, shape (T,)
        Seconds.

    Returns
    -------
    ndarray, float64, shape (T, 9)
        Columns in the order of :meth:`MouthState.names`.

    Raises
    ------
    ValueError
        If the timeline is empty, malformed or has an unknown phone.

    Examples
    --------
    >>> tl = [{"phone": "sil", "start": 0, "end": 0.2}, {"phone": "m", "start": 0.2, "end": 0.3},
    ...       {"phone": "aa", "start": 0.3, "end": 0.5}]
    >>> p = coarticulate(tl, [0.25, 0.4])
    >>> bool(p[0, 5] > 0.9), bool(p[1, 0] > 8)  # closed at the m, open jaw at the aa
    (True, True)
    """
    checked = _check_phones(phones)
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    visemes = _visemes.resolve_hh([p for p, _, _ in checked])
    targets = np.stack([phone_target(p, v).to_array() for (p, _, _), v in zip(checked, visemes)])
    centres = np.array([(s + e) / 2 for _, s, e in checked])
    halfdur = np.array([max((e - s) / 2, 0.005) for _, s, e in checked])
    params = np.array([DOMINANCE[phone_class(p)] for p, _, _ in checked])
    alpha, th_before, th_after, power = params.T
    tau = t[None, :] - centres[:, None]
    # Distance outside the phone's own interval counts: a long phone holds its target.
    outside = np.maximum(np.abs(tau) - 0.35 * halfdur[:, None], 0.0)
    theta = np.where(tau < 0, th_before[:, None], th_after[:, None])
    dom = alpha[:, None] * np.exp(-theta * outside ** power[:, None])
    dom = np.maximum(dom, 1e-300)
    return (dom[:, :, None] * targets[:, None, :]).sum(0) / dom.sum(0)[:, None]
