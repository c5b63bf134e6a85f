"""Words in prim and material names, in the languages artists name things in.

Names are hints: a name alone never makes a container ground, and a part's name is weighed
before its geometry only because artists who name a part ``Window`` are usually right.
"""

from __future__ import annotations

import re
import unicodedata
from functools import lru_cache

BUILDING_WORDS = ("building", "bldg", "house", "tower", "block", "apartment", "garage", "shop", "church",
                  "hall", "facade", "ruin", "barn", "office", "hotel", "school", "factory", "warehouse",
                  "casa", "haus", "maison", "edificio", "gebaeude", "gebaude", "immeuble", "palazzo",
                  "flat", "hospital", "bank", "store", "cottage", "villa", "hut", "shed",
                  "silo", "chapel", "temple", "castle")
TREE_WORDS = ("tree", "pine", "oak", "birch", "palm", "bush", "shrub", "baum", "arbre", "arbol")
GROUND_WORDS = ("ground", "terrain", "landscape", "street", "road", "pavement", "floor", "sol",
                "boden", "suelo", "plaza", "sidewalk", "grass", "land", "heightfield")

# (role, words) in order of precedence; material names are read with the same table
PART_WORDS = (
    ("window", ("window", "fenster", "fenetre", "ventana", "finestra", "okno", "janela", "raam",
                "vindu", "fonster", "ikkuna", "mado")),
    ("glass", ("glass", "glas", "pane", "verre", "vitre", "vitrage", "vidrio", "cristal", "vetro",
               "szklo", "sklo", "steklo", "lasi", "glazing", "glazed")),
    ("door", ("door", "gate", "tur", "tuer", "porte", "puerta", "porta", "deur", "drzwi", "dvere",
              "dver", "ovi", "portao")),
    ("roof", ("roof", "gable", "dach", "toit", "tejado", "techo", "tetto", "dak", "telhado", "shingle",
              "shingles", "roofing")),
    ("floor", ("floor", "slab", "ceiling", "boden", "decke", "plancher", "suelo", "pavimento", "piso",
               "storey", "deck")),
    ("column", ("column", "pillar", "pilaster", "saeule", "colonne", "columna", "colonna")),
    ("stairs", ("stair", "stairs", "step", "steps", "treppe", "escalier", "escalera", "scala", "ladder")),
    ("wall", ("wall", "facade", "chimney", "wand", "mauer", "mur", "muro", "pared", "parede",
              "brick", "bricks", "plaster", "concrete", "stucco", "masonry", "siding")),
)
# Cyrillic, CJK and other names the ASCII tokens above cannot spell
PART_SUBSTRINGS = (
    ("window", ("окно", "窓", "窗")),
    ("glass", ("стекл", "玻璃", "ガラス", "硝子")),
    ("door", ("двер", "ドア", "门", "門")),
    ("roof", ("крыш", "屋根", "屋顶", "屋頂")),
    ("wall", ("стен", "壁", "墙", "牆")),
)


def _ascii(name: str) -> str:
    return unicodedata.normalize("NFKD", name).encode("ascii", "ignore").decode()


@lru_cache(maxsize=65536)
def _tokens(name: str) -> tuple:
    spaced = re.sub(r"([a-z])([A-Z])", r"\1 \2", _ascii(name))
    return tuple(re.findall(r"[a-z]+", spaced.lower()))


def name_tokens(name: str) -> list[str]:
    """Lower-case words of a name: ``"WallSouth_F0"`` -> ``["wall", "south", "f"]``, ``"Tür"`` -> ``["tur"]``."""
    return list(_tokens(name))


def word_match(name: str, words, plural: bool = True, compound: bool = False) -> bool:
    return _word_match(name, tuple(words), plural, compound)


@lru_cache(maxsize=65536)
def _word_match(name: str, words: tuple, plural: bool, compound: bool) -> bool:
    """Whether a whole word of ``name`` is one of ``words`` (or its plural, or, with
    ``compound``, a compound ending in it: "townhouse"). "Street" does not match "tree"."""
    for token in _tokens(name):
        for w in words:
            if token == w or (plural and token in (w + "s", w + "es")):
                return True
            if compound and token.endswith(w) and len(token) >= len(w) + 3:
                return True
    return False


@lru_cache(maxsize=65536)
def part_word(name: str) -> str | None:
    """The part role a name spells, if any (``"Fenster_02"`` -> ``"window"``, ``"RoofBlack"`` -> ``"roof"``)."""
    if not name:
        return None
    for role, words in PART_WORDS:
        if word_match(name, words):
            return role
    low = name.lower()
    for role, subs in PART_SUBSTRINGS:
        if any(s in low for s in subs):
            return role
    return None
