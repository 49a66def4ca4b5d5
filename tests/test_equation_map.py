"""docs/architecture.md maps each equation of the paper to one symbol: every symbol it
names exists, so the map cannot drift from the code unnoticed."""

import importlib
import re
from pathlib import Path

import lsdtorch

DOC = Path(__file__).resolve().parents[1] / "docs" / "architecture.md"


def _resolve(dotted: str):
    """``models.policy.StablePolicy.forward`` -> the object, or ``None``."""
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module("lsdtorch." + ".".join(parts[:i]))
        except ImportError:
            continue
        for attr in parts[i:]:
            obj = getattr(obj, attr, None)
            if obj is None:
                return None
        return obj
    return None


def test_every_symbol_of_the_equation_map_exists():
    text = DOC.read_text()
    table = text[text.index("## Where each equation of the paper lives") :]
    table = table[: table.find("\n## ", 5)] if "\n## " in table[5:] else table
    dotted = re.findall(r"`((?:models|learn|check|obstacles|robot|experiments)\.[\w.]+)`", table)
    bare = re.findall(r"`((?:StablePolicy|Energy|Controller|DescentLaw)\.\w+)`", table)
    assert len(dotted) >= 15  # the table is there and was read
    missing = [d for d in dotted if _resolve(d) is None]
    missing += [b for b in bare if not hasattr(getattr(lsdtorch, b.split(".")[0]), b.split(".")[1])]
    assert not missing, f"docs/architecture.md names symbols that do not exist: {missing}"
