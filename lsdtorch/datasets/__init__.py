"""Demonstrations and the loaders that make them."""

from ._demonstrations import Demonstrations
from ._lasa import LASA_NAMES, lasa_names, load_lasa, load_lasa_lifted
from ._npz import load_npz, save_npz

__all__ = [
    "LASA_NAMES",
    "Demonstrations",
    "lasa_names",
    "load_lasa",
    "load_lasa_lifted",
    "load_npz",
    "save_npz",
]
