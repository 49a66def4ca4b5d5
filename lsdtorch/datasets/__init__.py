"""Demonstrations and the loaders that make them."""

from ._demonstrations import Demonstrations
from ._lasa import LASA_NAMES, lasa_names, load_lasa, load_lasa_lifted
from ._legs import split_legs, via_indices
from ._npz import load_npz, save_npz
from ._synthetic import helix_demos, synthetic_demos

__all__ = [
    "LASA_NAMES",
    "Demonstrations",
    "helix_demos",
    "lasa_names",
    "load_lasa",
    "load_lasa_lifted",
    "load_npz",
    "save_npz",
    "split_legs",
    "synthetic_demos",
    "via_indices",
]
