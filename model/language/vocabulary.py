"""Category nouns → the project's category names (DESIGN section 9, issue 23).

A category is a name of the size-prior table (`model/size_priors.py`: "car", "pedestrian",
"night stand", "lamp", ...) or, for an object the table has no size for, a COCO-80 label as COCO
spells it ("dog", "traffic light", "fire hydrant"). `NOUNS` maps every name a person or a
detector uses to one category: the table's own names and `SYNONYMS`, the 80 COCO labels
(`COCO_LABELS`), the 24 Open Images labels of the Objectron detector, and the everyday words
below (person / man / woman / kid → pedestrian; sedan / SUV → car; lorry → truck; ...). Plurals
are read as their singular ("three women", "the buses", "knives").

A noun that no table names is mapped by the MiniLM sentence encoder (`model/language/minilm.py`)
to the nearest known noun, and accepted only when the cosine similarity reaches
`ENCODER_THRESHOLD`: chosen in bench/vocabulary_threshold.py on words that appear neither here nor
in real_dev ("limousine" → car, "toddler" → pedestrian; "cloud", "idea" → none); its results are
in bench/results/vocabulary_threshold.json.

    category_of("automobile")      -> "car"
    category_of("bike rider")      -> "cyclist"
    category_of("limousine")       -> "car"          (by the encoder)
    category_of("happiness")       -> None
    find_nouns("the man left of the lorry")  -> [NounMatch("man", "pedestrian", 1, 2), ...]
"""

from __future__ import annotations

import functools
import logging
import re
import threading
from dataclasses import dataclass

import numpy as np

from model.geometry.size_priors import ALL_PRIORS, SYNONYMS, canonical_category

logger = logging.getLogger(__name__)

# The 80 COCO detection labels, as COCO spells them (the coco detector's label names).
COCO_LABELS: tuple[str, ...] = (
    "person", "bicycle", "car", "motorcycle", "airplane", "bus", "train", "truck", "boat",
    "traffic light", "fire hydrant", "stop sign", "parking meter", "bench", "bird", "cat", "dog",
    "horse", "sheep", "cow", "elephant", "bear", "zebra", "giraffe", "backpack", "umbrella",
    "handbag", "tie", "suitcase", "frisbee", "skis", "snowboard", "sports ball", "kite",
    "baseball bat", "baseball glove", "skateboard", "surfboard", "tennis racket", "bottle",
    "wine glass", "cup", "fork", "knife", "spoon", "bowl", "banana", "apple", "sandwich",
    "orange", "broccoli", "carrot", "hot dog", "pizza", "donut", "cake", "chair", "couch",
    "potted plant", "bed", "dining table", "toilet", "tv", "laptop", "mouse", "remote",
    "keyboard", "cell phone", "microwave", "oven", "toaster", "sink", "refrigerator", "book",
    "clock", "vase", "scissors", "teddy bear", "hair drier", "toothbrush",
)  # fmt: skip

# Open Images names of the Objectron detector (model/detector.py LABELS) whose category is not
# their lower-cased name.
OPENIMAGES_NOUNS: dict[str, str] = {
    "computer mouse": "mouse",
    "computer monitor": "monitor",
    "coffee cup": "cup",
    "high heels": "shoe",
    "footwear": "shoe",
    "boot": "shoe",
    "cattle": "cow",
    "vehicle": "car",
}

# Everyday names → category, beyond the size-prior table's SYNONYMS and the COCO labels.
EVERYDAY: dict[str, str] = {
    # people
    **dict.fromkeys(
        (
            "person", "people", "man", "woman", "guy", "kid", "child", "boy", "girl", "lady",
            "gentleman", "human", "walker", "passerby", "passer by", "jogger", "runner",
            "individual", "adult", "teenager", "someone", "somebody", "figure", "bystander",
            "tourist", "shopper", "commuter", "worker", "policeman", "officer",
        ),
        "pedestrian",
    ),
    **dict.fromkeys(
        (
            "cyclist", "bicyclist", "bike rider", "bicycle rider", "rider", "biker",
            "person on a bike", "person on a bicycle", "man on a bike", "woman on a bike",
            "person riding a bike", "person riding a bicycle", "man riding a bike",
            "woman riding a bike", "person cycling",
        ),
        "cyclist",
    ),
    # road vehicles
    **dict.fromkeys(
        (
            "automobile", "sedan", "saloon", "hatchback", "suv", "coupe", "convertible",
            "taxi", "cab", "jeep", "wagon", "station wagon", "estate car", "sports car",
            "motorcar", "passenger car", "parked car", "vehicle",
        ),
        "car",
    ),
    **dict.fromkeys(("minivan", "camper van", "delivery van", "panel van", "mpv"), "van"),
    **dict.fromkeys(
        (
            "lorry", "pickup", "pickup truck", "semi", "semi truck", "tractor trailer",
            "dump truck", "box truck", "delivery truck", "big rig",
        ),
        "truck",
    ),
    **dict.fromkeys(("coach", "minibus", "school bus", "double decker"), "bus"),
    **dict.fromkeys(("streetcar", "trolley", "tramway", "light rail"), "tram"),
    **dict.fromkeys(("motorbike", "scooter", "moped", "motorcycle"), "motorcycle"),
    **dict.fromkeys(
        (
            "excavator", "digger", "bulldozer", "backhoe", "crane", "mobile crane",
            "cement mixer", "concrete mixer", "forklift", "road roller", "steamroller",
            "wheel loader", "front loader", "construction machine",
        ),
        "construction vehicle",
    ),
    "bike": "bicycle",
    **dict.fromkeys(("cone", "pylon", "traffic pylon"), "traffic cone"),
    **dict.fromkeys(("roadblock", "road barrier", "crash barrier"), "barrier"),
    # furniture and rooms
    **dict.fromkeys(("couch", "settee", "sofa"), "sofa"),
    **dict.fromkeys(
        ("nightstand", "bedside table", "night table", "bedside cabinet", "night stand"),
        "night stand",
    ),
    **dict.fromkeys(("bookcase", "book shelf", "bookshelf"), "bookshelf"),
    **dict.fromkeys(("shelf", "shelving", "shelving unit"), "shelves"),
    **dict.fromkeys(("armchair", "stool", "seat", "office chair"), "chair"),
    **dict.fromkeys(("writing desk", "office desk"), "desk"),
    **dict.fromkeys(("chest of drawers", "bureau"), "dresser"),
    **dict.fromkeys(("dining table", "coffee table", "kitchen table", "side table"), "table"),
    **dict.fromkeys(("loo", "wc", "lavatory"), "toilet"),
    **dict.fromkeys(("bath", "tub"), "bathtub"),
    **dict.fromkeys(("footstool", "pouf", "pouffe", "hassock"), "ottoman"),
    **dict.fromkeys(
        ("desk lamp", "floor lamp", "table lamp", "bedside lamp", "reading lamp", "light"),
        "lamp",
    ),
    **dict.fromkeys(("dresser mirror", "looking glass", "wall mirror"), "mirror"),
    **dict.fromkeys(("beamer", "video projector"), "projector"),
    **dict.fromkeys(("light switch", "wall switch"), "switch"),
    **dict.fromkeys(("cupboard", "wardrobe", "closet"), "cabinet"),
    **dict.fromkeys(("painting", "photo", "photograph", "poster", "artwork"), "picture"),
    "cushion": "pillow",
    **dict.fromkeys(("carton", "crate"), "box"),
    "basin": "sink",
    **dict.fromkeys(("countertop", "worktop"), "counter"),
    "column": "pillar",
    # screens and small things
    **dict.fromkeys(("tv", "telly", "tv set", "television set"), "television"),
    **dict.fromkeys(("screen", "display", "computer screen", "computer monitor"), "monitor"),
    "fridge": "refrigerator",
    **dict.fromkeys(
        ("trash can", "dustbin", "garbage can", "wastebasket", "rubbish bin", "waste bin"),
        "bin",
    ),
    **dict.fromkeys(("mug", "coffee cup", "teacup"), "cup"),
    **dict.fromkeys(("notebook computer", "notebook"), "laptop"),
    **dict.fromkeys(("sneaker", "trainer", "boot"), "shoe"),
    # COCO objects under other names
    **dict.fromkeys(("plane", "aeroplane", "aircraft", "jet", "airliner"), "airplane"),
    **dict.fromkeys(("locomotive", "railcar"), "train"),
    **dict.fromkeys(("ship", "sailboat", "yacht", "canoe", "kayak"), "boat"),
    **dict.fromkeys(("traffic signal", "stoplight", "stop light"), "traffic light"),
    "hydrant": "fire hydrant",
    "park bench": "bench",
    **dict.fromkeys(("kitten", "kitty"), "cat"),
    **dict.fromkeys(("puppy", "doggy"), "dog"),
    **dict.fromkeys(("pony",), "horse"),
    **dict.fromkeys(("lamb",), "sheep"),
    **dict.fromkeys(("cattle", "calf", "bull", "ox"), "cow"),
    **dict.fromkeys(("rucksack", "knapsack"), "backpack"),
    **dict.fromkeys(("purse", "handbag"), "handbag"),
    **dict.fromkeys(("necktie",), "tie"),
    **dict.fromkeys(("luggage", "trolley case"), "suitcase"),
    **dict.fromkeys(
        ("ball", "football", "soccer ball", "basketball", "tennis ball", "volleyball"),
        "sports ball",
    ),
    "racket": "tennis racket",
    "glass": "wine glass",
    "doughnut": "donut",
    **dict.fromkeys(("houseplant", "flower pot", "pot plant", "potted plant"), "plant"),
    **dict.fromkeys(("remote control", "tv remote"), "remote"),
    **dict.fromkeys(("mobile phone", "smartphone", "cellphone", "mobile", "cell phone"), "phone"),
    **dict.fromkeys(("teddy",), "teddy bear"),
    **dict.fromkeys(("hair dryer", "hairdryer"), "hair drier"),
}  # fmt: skip

# "a guy on a bike", "the woman riding the bicycle": a cyclist.
EVERYDAY |= {
    f"{rider} {on} {bike}": "cyclist"
    for rider in ("person", "man", "woman", "guy", "kid", "child", "boy", "girl", "lady")
    for on in ("on a", "on the", "on", "riding a", "riding the", "riding", "with a")
    for bike in ("bike", "bicycle")
}

# "the man on the motorbike", "a motorcycle rider": the motorcycle, whose box holds its rider (as
# nuScenes draws it).
EVERYDAY |= {
    f"{rider} {on} {bike}": "motorcycle"
    for rider in ("person", "man", "woman", "guy", "rider", "driver")
    for on in ("on a", "on the", "on", "riding a", "riding the", "riding")
    for bike in ("motorcycle", "motorbike", "scooter", "moped")
}
EVERYDAY |= dict.fromkeys(
    ("motorcyclist", "motorbike rider", "motorcycle rider", "scooter rider"), "motorcycle"
)

# COCO labels whose category is a size-prior name.
COCO_TO_CATEGORY: dict[str, str] = {
    "person": "pedestrian",
    "couch": "sofa",
    "dining table": "table",
    "tv": "television",
    "potted plant": "plant",
    "cell phone": "phone",
}


def _nouns() -> dict[str, str]:
    nouns: dict[str, str] = {name: name for name in ALL_PRIORS}
    nouns |= {label: COCO_TO_CATEGORY.get(label, label) for label in COCO_LABELS}
    nouns |= SYNONYMS
    nouns |= OPENIMAGES_NOUNS
    nouns |= EVERYDAY
    nouns["dresser mirror"] = "mirror"
    return nouns


NOUNS: dict[str, str] = _nouns()
CATEGORIES: frozenset[str] = frozenset(NOUNS.values())
assert all(NOUNS[v] == v for v in CATEGORIES), "every category is a noun that names itself"

# Plurals the suffix rules below get wrong.
IRREGULAR_PLURALS: dict[str, str] = {
    "people": "person",
    "men": "man",
    "women": "woman",
    "children": "child",
    "persons": "person",
    "gentlemen": "gentleman",
    "policemen": "policeman",
    "mice": "mouse",
    "feet": "foot",
    "knives": "knife",
    "shelves": "shelf",
    "bookshelves": "bookshelf",
    "ladies": "lady",
    "buses": "bus",
    "passersby": "passerby",
    "passers by": "passer by",
    "skis": "skis",
    "scissors": "scissors",
}
# Cosine similarity a noun's MiniLM embedding needs with its nearest known noun to be taken
# as that noun's category: bench/vocabulary_threshold.py, on words in neither NOUNS nor real_dev
# (bench/results/vocabulary_threshold.json; the threshold of the best held-out accuracy).
ENCODER_THRESHOLD = 0.64
MAX_NOUN_WORDS = max(len(n.split()) for n in NOUNS)

_WORD = re.compile(r"[a-z0-9]+(?:'[a-z]+)?")


def words_of(text: str) -> list[str]:
    """Lower-case words of `text`; hyphens, underscores and punctuation separate words."""
    return _WORD.findall(text.lower().replace("_", " "))


def singular(word: str) -> str:
    """The singular of an English noun (rules for regular plurals, a table for the rest)."""
    if word in IRREGULAR_PLURALS:
        return IRREGULAR_PLURALS[word]
    if len(word) <= 3 or word.endswith(("ss", "us", "is")):
        return word
    if word.endswith("ies"):
        return word[:-3] + "y"
    if word.endswith(("ches", "shes", "xes", "zes", "sses")):
        return word[:-2]
    if word.endswith("s"):
        return word[:-1]
    return word


def lookup(phrase: str) -> str | None:
    """The category of a known noun phrase (its last word may be plural), or None."""
    words = words_of(phrase)
    if not words:
        return None
    key = " ".join(words)
    if key in NOUNS:
        return NOUNS[key]
    key = " ".join([*words[:-1], singular(words[-1])])
    return NOUNS.get(key)


@dataclass(frozen=True)
class NounMatch:
    """A known noun phrase in a list of words: `words[start:end]` names `category`."""

    text: str
    category: str
    start: int  # word index
    end: int  # word index, exclusive


def find_nouns(words: list[str]) -> list[NounMatch]:
    """Every known noun phrase in `words`, left to right, longest first where they overlap
    ("the night stand" is one "night stand", not a "stand")."""
    found: list[NounMatch] = []
    i = 0
    while i < len(words):
        for n in range(min(MAX_NOUN_WORDS, len(words) - i), 0, -1):
            phrase = " ".join(words[i : i + n])
            category = lookup(phrase)
            if category is not None:
                found.append(NounMatch(phrase, category, i, i + n))
                i += n
                break
        else:
            i += 1
    return found


def head_noun(words: list[str]) -> NounMatch | None:
    """The noun phrase that names what `words` are about: the first known noun, and of nouns
    adjacent to it the last ("the desk chair" is a chair, "the orange car" a car)."""
    found = find_nouns(words)
    if not found:
        return None
    head = found[0]
    for nxt in found[1:]:
        if nxt.start != head.end:
            break
        head = nxt
    return head


def prompt_category(text: str) -> str | None:
    """The size table's category a prompt's text names, as a caption's is read: its head noun by
    the vocabulary's tables ("the bike rider" is a cyclist, "the footstool" an ottoman, "the
    kid" a pedestrian; no encoder, so a box or point prompt costs no more), else a table name
    in it ("night_stand"), else None."""
    head = head_noun(words_of(text))
    if head is not None and head.category in ALL_PRIORS:
        return head.category
    return canonical_category(text)


def prompt_size_prior(text: str) -> tuple[float, float, float] | None:
    """Mean (length, height, width) of the category a prompt's text names (`prompt_category`)."""
    category = prompt_category(text)
    return None if category is None else ALL_PRIORS[category]


class _NounIndex:
    """MiniLM embeddings of every known noun, computed once per process on first use."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._nouns: list[str] = []
        self._vectors: np.ndarray | None = None

    def nearest(self, phrase: str) -> tuple[str, float]:
        """The known noun nearest to `phrase` and its cosine similarity."""
        from model.language.minilm import SentenceEncoder

        encoder = SentenceEncoder.load()
        with self._lock:
            if self._vectors is None:
                self._nouns = sorted(NOUNS)
                self._vectors = encoder.encode(self._nouns)  # (N, 384)
        similarity = self._vectors @ encoder.encode([phrase])[0]  # (N,)
        best = int(np.argmax(similarity))
        return self._nouns[best], float(similarity[best])


_INDEX = _NounIndex()


def nearest_noun(phrase: str) -> tuple[str, float]:
    """The known noun whose MiniLM embedding is nearest `phrase`'s, and the cosine similarity."""
    words = words_of(phrase)
    if not words:
        raise ValueError(f"no word in {phrase!r}")
    return _nearest(" ".join(words))


@functools.lru_cache(maxsize=4096)
def _nearest(words: str) -> tuple[str, float]:
    """`_INDEX.nearest`, remembered: one caption is parsed several times in a request and in
    each later turn of a conversation, and this is the parse's one costly step."""
    return _INDEX.nearest(words)


def category_of(noun: str, use_encoder: bool = True) -> str | None:
    """The project category a noun (or noun phrase) names, or None.

    Known nouns and their plurals by table, then a compound by its known last words (its head
    noun: "police car" → car); any other noun by the MiniLM encoder's nearest known noun when the
    similarity reaches `ENCODER_THRESHOLD` (`use_encoder=False`: tables only)."""
    if not isinstance(noun, str):
        raise TypeError(f"noun must be a str, got {type(noun).__name__}")
    if not words_of(noun):
        return None
    if (category := lookup(noun)) is not None:
        return category
    words = words_of(noun)
    for start in range(1, len(words)):  # English compounds end on their head noun
        if (category := lookup(" ".join(words[start:]))) is not None:
            return category  # "wine bottle" → bottle, "police car" → car
    if not use_encoder or not encoder_available():
        return None
    nearest, similarity = nearest_noun(noun)
    return NOUNS[nearest] if similarity >= ENCODER_THRESHOLD else None


@functools.cache
def encoder_available() -> bool:
    """Whether the MiniLM encoder loads; without it (its package not installed, or files that
    fail their SHA-256) unknown nouns stay unknown, said once in the log."""
    from model.language.minilm import SentenceEncoder

    try:
        SentenceEncoder.load()
    except (OSError, ValueError) as err:
        logger.warning("MiniLM sentence encoder not loaded (%s): unknown nouns stay unknown", err)
        return False
    return True


def same_category(detected: str | None, wanted: str | None) -> bool:
    """Whether a detection of category `detected` can be an object a caption calls `wanted`
    ("book" detections stand for "books", a "shelves" one for a "bookshelf")."""
    if detected is None or wanted is None:
        return False
    return detected == wanted or frozenset((detected, wanted)) in _KINDRED


# Categories a detector's label cannot tell apart from the caption's.
_KINDRED = {
    frozenset(("book", "books")),
    frozenset(("shelves", "bookshelf")),
    frozenset(("table", "desk")),
    frozenset(("monitor", "television")),
    frozenset(("pedestrian", "person sitting")),
}
