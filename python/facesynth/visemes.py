"""The one phone-to-viseme table: the 17 visemes of the paper's Table 1.

Phones are ARPAbet in lower case (the CMU/PocketSphinx set), with ``sil`` for silence.
Table 1 lists the BEEP phones it covers; the phones it leaves out are placed by mouth
shape:

- ``ao`` (caught) is open and rounded: viseme 16 (O), beside ``oh``/``ow``/``oy``.
- ``ay`` (bite) starts open: viseme 10 (A); ``ey`` (bait) starts mid-front: viseme 11 (e).
  Diphthongs may be split into two halves with :data:`DIPHTHONG_SPLIT`.
- ``hh`` has no mouth shape of its own: it takes the viseme of the phone after it, in
  English a vowel or a glide ("hue": y) (``resolve_hh``); at the end of an utterance it is 0.
- ``y`` (yes) is a spread palatal glide like ``iy``: viseme 12 (I).
- ``zh`` (measure) is post-alveolar like ``sh``: viseme 6.
- ``ng`` (sing) is velar like ``k``/``g``: viseme 5.
- ``ax``/``ah`` follow Table 1 (11 and 10); ``ih``/``iy`` 12; ``uh``/``uw``/``aw`` 13. The
  recogniser's CMU set has no ``ax`` (nor ``oh``): it says ``ah`` for a schwa and ``aa`` for
  the British "top" vowel, so those come out as viseme 10; the rig's eSpeak truth keeps
  ``ax`` (11) and ``oh`` (16).
"""

from __future__ import annotations

from collections.abc import Sequence

#: Names of the 17 visemes: index -> (MPEG-4 label, example).
VISEMES: tuple[tuple[str, str], ...] = (
    ("#", "silence"),
    ("p,b,m", "put, bed, me"),
    ("f,v", "far, voice"),
    ("T,D", "think, the"),
    ("t,d", "tip, do"),
    ("k,g", "cold, gap"),
    ("tS,dZ,S", "chair, join, she"),
    ("s,z", "sir, zeal"),
    ("n,l", "not, loud"),
    ("r", "red"),
    ("A", "car, and"),
    ("e", "bed, the"),
    ("I", "in, me"),
    ("U", "loud, book, do"),
    ("er", "sir"),
    ("w", "with"),
    ("O", "top, cold, voice"),
)

NUM_VISEMES = len(VISEMES)

#: ARPAbet phone (lower case) -> viseme index.
PHONE_TO_VISEME: dict[str, int] = {
    "sil": 0,
    "p": 1, "b": 1, "m": 1,
    "f": 2, "v": 2,
    "th": 3, "dh": 3,
    "t": 4, "d": 4,
    "k": 5, "g": 5, "ng": 5,
    "ch": 6, "jh": 6, "sh": 6, "zh": 6,
    "s": 7, "z": 7,
    "n": 8, "l": 8,
    "r": 9,
    "aa": 10, "ae": 10, "ah": 10, "ay": 10,
    "eh": 11, "ax": 11, "ey": 11,
    "ih": 12, "iy": 12, "y": 12,
    "aw": 13, "uh": 13, "uw": 13,
    "er": 14,
    "w": 15,
    "oh": 16, "ow": 16, "oy": 16, "ao": 16,
    "hh": -1,  # takes the next vowel's viseme: see resolve_hh
}  # fmt: skip

#: Diphthongs that may be split in two halves: phone -> (first viseme, second viseme).
DIPHTHONG_SPLIT: dict[str, tuple[int, int]] = {
    "ay": (10, 12),
    "ey": (11, 12),
    "oy": (16, 12),
    "aw": (10, 13),
    "ow": (16, 13),
}

#: Stops: their viseme starts at the closure, not at the burst.
STOPS = frozenset({"p", "b", "t", "d", "k", "g"})

VOWELS = frozenset(
    {"aa", "ae", "ah", "ao", "aw", "ax", "ay", "eh", "er", "ey", "ih", "iy", "oh", "ow", "oy", "uh", "uw"}
)


def phone_viseme(phone: str) -> int:
    """The viseme index of one ARPAbet phone (``hh`` gives -1: use :func:`resolve_hh`).

    Parameters
    ----------
    phone : str
        ARPAbet phone, any case, stress digits allowed (``"AH0"``).

    Returns
    -------
    int
        0..16, or -1 for ``hh``.

    Raises
    ------
    ValueError
        If the phone is not in the table.

    Examples
    --------
    >>> phone_viseme("B"), phone_viseme("aa1"), phone_viseme("sil")
    (1, 10, 0)
    """
    key = phone.lower().rstrip("012")
    if key in ("", "sp", "pau", "<sil>", "silence", "+spn+", "+nsn+", "++noise++"):
        key = "sil"
    try:
        return PHONE_TO_VISEME[key]
    except KeyError:
        raise ValueError(f"phone: {phone!r} is not an ARPAbet phone of the viseme table") from None


def resolve_hh(phones: Sequence[str]) -> list[int]:
    """Visemes of a phone sequence, ``hh`` taking the viseme of the next phone that has one.

    Examples
    --------
    >>> resolve_hh(["sil", "hh", "ah", "l", "ow", "hh"])
    [0, 10, 10, 8, 16, 0]
    """
    visemes = [phone_viseme(p) for p in phones]
    for i in range(len(visemes) - 1, -1, -1):
        if visemes[i] == -1:
            nxt = next((visemes[j] for j in range(i + 1, len(visemes)) if visemes[j] != -1), 0)
            visemes[i] = nxt
    return visemes
