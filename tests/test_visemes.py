"""The one phone-to-viseme table against the paper's Table 1 and the recogniser's phone set."""

from __future__ import annotations

import os

import pytest

from facesynth.visemes import (
    DIPHTHONG_SPLIT,
    NUM_VISEMES,
    PHONE_TO_VISEME,
    STOPS,
    VISEMES,
    VOWELS,
    phone_viseme,
    resolve_hh,
)

# Table 1 of the paper, typed from the paper: viseme -> BEEP phones.
TABLE_1 = {
    0: ["sil"], 1: ["p", "b", "m"], 2: ["f", "v"], 3: ["th", "dh"], 4: ["t", "d"], 5: ["k", "g"],
    6: ["ch", "jh", "sh"], 7: ["s", "z"], 8: ["n", "l"], 9: ["r"], 10: ["aa", "ae", "ah"],
    11: ["eh", "ax"], 12: ["ih", "iy"], 13: ["aw", "uh", "uw"], 14: ["er"], 15: ["w"],
    16: ["oh", "ow", "oy"],
}  # fmt: skip


def _cmu_phones() -> set[str]:
    pocketsphinx = pytest.importorskip("pocketsphinx")
    path = os.path.join(pocketsphinx.get_model_path(), "en-us", "cmudict-en-us.dict")
    phones: set[str] = set()
    with open(path, encoding="utf-8", errors="replace") as fh:
        for line in fh:
            phones.update(p.lower() for p in line.split()[1:])
    return phones


def test_table_1_exactly() -> None:
    assert NUM_VISEMES == 17 == len(VISEMES)
    for vis, phones in TABLE_1.items():
        for p in phones:
            assert PHONE_TO_VISEME[p] == vis, p


def test_every_recogniser_phone_has_a_viseme() -> None:
    cmu = _cmu_phones()
    assert len(cmu) == 39  # the CMU set, without stress marks in this dictionary
    for p in cmu:
        v = phone_viseme(p)
        assert v == -1 if p == "hh" else 0 <= v < NUM_VISEMES
    # the phones Table 1 leaves out are placed by mouth shape
    assert phone_viseme("ao") == 16 and phone_viseme("ay") == 10 and phone_viseme("ey") == 11
    assert phone_viseme("y") == 12 and phone_viseme("zh") == 6 and phone_viseme("ng") == 5


def test_every_rig_phone_maps_through_the_same_table() -> None:
    from facesynth.rig.speech import ESPEAK_TO_ARPABET

    for mnemonic, arpabet in ESPEAK_TO_ARPABET.items():
        assert arpabet in PHONE_TO_VISEME, (mnemonic, arpabet)


def test_phone_viseme_forms_and_errors() -> None:
    assert phone_viseme("AH0") == 10 and phone_viseme("Uw1") == 13 and phone_viseme("+NSN+") == 0
    with pytest.raises(ValueError, match="'xx'"):
        phone_viseme("xx")


def test_hh_takes_the_next_vowel() -> None:
    assert resolve_hh(["sil", "hh", "iy", "hh", "hh", "aa", "hh"]) == [0, 12, 12, 10, 10, 10, 0]
    assert resolve_hh(["hh", "w", "ay"]) == [15, 15, 10]  # the next phone with a shape


def test_groups_are_consistent() -> None:
    assert STOPS <= PHONE_TO_VISEME.keys() and VOWELS <= PHONE_TO_VISEME.keys()
    for phone, (a, b) in DIPHTHONG_SPLIT.items():
        assert phone in VOWELS and 10 <= a <= 16 and 10 <= b <= 16 and a != b
        assert PHONE_TO_VISEME[phone] in (a, 13, 16)
