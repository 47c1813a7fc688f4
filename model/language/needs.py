"""A need named in a question, mapped to the categories of objects that meet it (DESIGN section 9).

"I am tired, where can I lie down?" names no object; the bed meets it. As the LLMI3D paper's
IG3D-SUNRGBD-VQA questions do, such a question is answered with the object and its 3D box. Each
category has a few short sentences of what it is for (`USES`); the question and the sentences
are embedded with the MiniLM sentence encoder (model/language/minilm.py) and a category scores
its best sentence's cosine similarity with the question. Categories scoring at least
`MIN_SIMILARITY` are the need's, best first; none: the question names no need this table knows.

The table covers the project's size-prior categories (model/geometry/size_priors.py) and the indoor
things users name often (lamp, ottoman, mirror, projector, switch, bookshelf, ...). The
sentences are written in the words people use for a need (what you do with the thing), not the
words of any evaluation set, and the threshold was chosen on our own phrasings
(tests/model/language/test_needs.py): between the lowest score of a need phrasing's right
category and the highest score of a question that names no need.
"""

from __future__ import annotations

import re
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

# Cosine similarity a category's best use sentence needs with the question (see the docstring).
MIN_SIMILARITY = 0.40
# The categories that are people, and a question that asks for one ("who ...", "which person").
PEOPLE = frozenset({"pedestrian", "cyclist"})
WHO = re.compile(
    r"\s*(?:\W*\w+\W+){0,3}?(?:who|whom|whose|which (?:person|people|one of the people)"
    r"|anyone|anybody|someone|somebody)\b",
    re.I,
)

USES: dict[str, tuple[str, ...]] = {
    "backpack": ("a backpack to carry your things on your back", "a bag for a hike or school"),
    "bench": ("a bench to sit down on outside", "a long seat in a park or at a bus stop"),
    "clock": ("a clock to tell the time", "something that shows what time it is"),
    "fire hydrant": (
        "a fire hydrant where firefighters connect their hoses",
        "a street water outlet for putting out a fire",
    ),
    "keyboard": ("a keyboard to type on", "keys for writing text into a computer"),
    "phone": ("a phone to call someone or send a message", "a mobile to make a call"),
    "plant": ("a plant to water and look after", "something green and living in a pot"),
    "stop sign": ("a stop sign that tells drivers to stop", "a red road sign at a junction"),
    "suitcase": ("a suitcase to pack clothes for a trip", "luggage to take on a journey"),
    "traffic light": (
        "a traffic light that tells cars when to stop and go",
        "a signal showing red or green to drivers at a crossing",
    ),
    "vase": ("a vase to put flowers in", "a container for a bunch of cut flowers"),
    "bed": (
        "a bed to lie down and sleep on",
        "somewhere to rest or take a nap when you are tired",
    ),
    "sofa": ("a sofa to sit on and relax", "a couch where several people can sit together"),
    "chair": (
        "a chair to sit down on",
        "a seat for one person",
        "a chair to sit on at the dinner table or at a desk",
    ),
    "ottoman": (
        "an ottoman to rest your feet on",
        "a footstool to put your legs up while sitting",
        "somewhere to put your feet up",
    ),
    "table": ("a table to put things on or to eat at", "a surface to set down plates and cups"),
    "desk": ("a desk to work or write at", "a place to put a computer and work"),
    "night stand": (
        "a bedside table to keep a phone, glasses or a book within reach of the bed",
        "a small table next to the bed",
        "where to put your phone or glasses while you sleep",
    ),
    "dresser": ("a chest of drawers to store clothes", "drawers to keep folded clothes in"),
    "lamp": (
        "a lamp you switch on to read or to see in the dark",
        "a light when the room is too dark",
    ),
    "switch": (
        "a light switch on the wall to turn the room lights on or off",
        "a button to switch the ceiling light on",
        "a switch to flip or press when the room is dark",
    ),
    "mirror": (
        "a mirror to look at yourself, check your hair or your clothes",
        "see how you look before going out",
        "glass that shows your reflection",
    ),
    "projector": (
        "a projector that shows slides or a film on the wall or a screen",
        "a device to present a presentation to a room",
    ),
    "television": ("a television to watch shows and films", "a tv to watch the news on"),
    "monitor": ("a computer screen to look at your work", "a display for a computer"),
    "laptop": ("a laptop computer to type, browse the web or send email", "a portable computer"),
    "bookshelf": (
        "a bookshelf that holds books",
        "shelves to find a book to read or to store books",
        "furniture where you find something to read",
    ),
    "books": ("books to read", "something to read to pass the time"),
    "book": ("a book to read", "a novel to read"),
    "refrigerator": ("a fridge that keeps food and drinks cold", "where to get a cold drink"),
    "oven": ("an oven to bake or roast food", "where to cook a meal"),
    "microwave": ("a microwave to heat up food quickly", "warm up leftovers"),
    "sink": ("a sink to wash your hands or the dishes", "a tap with running water"),
    "toilet": ("a toilet to use the bathroom", "where to go to the loo"),
    "bathtub": ("a bathtub to take a bath", "where to soak in warm water"),
    "cup": ("a cup to drink coffee or tea from", "a mug for a hot drink"),
    "bottle": ("a bottle of water to drink", "a drink to quench thirst"),
    "bin": ("a bin to throw rubbish away", "a trash can for waste"),
    "door": ("a door to leave or enter the room", "the way out of the room"),
    "window": ("a window to let fresh air in or look outside", "open it for fresh air"),
    "pillow": ("a pillow to rest your head on", "a cushion for your head"),
    "cabinet": ("a cabinet to store things out of sight", "a cupboard for keeping things"),
    "box": ("a box to pack or carry things in", "a carton for storing items"),
    "shoe": ("shoes to wear on your feet", "footwear for going outside"),
    "camera": ("a camera to take photos", "something to take a picture with"),
    "car": (
        "a car to drive yourself and a few friends somewhere",
        "a small vehicle with four or five seats",
    ),
    "van": (
        "a van to move furniture or carry goods in one trip",
        "a van for moving house or delivering parcels",
        "a minivan that seats a large family or a group with their luggage",
    ),
    "truck": (
        "a truck that carries a heavy load of cargo",
        "a lorry for hauling freight and goods",
        "a truck to deliver heavy building materials like bricks or sand",
        "a truck to transport a lot of goods over a long way",
    ),
    "bus": (
        "a bus that carries many passengers, forty or fifty people",
        "public transport that takes a large group of people or a whole class",
    ),
    "tram": ("a tram on rails that carries passengers through the city",),
    "trailer": ("a trailer towed behind a vehicle to carry a load",),
    "construction vehicle": ("a digger or crane for building work and moving earth",),
    "motorcycle": ("a motorbike to ride fast on two wheels",),
    "bicycle": ("a bicycle to ride and pedal", "a bike to cycle on"),
    "cyclist": (
        "a cyclist, a person riding a bicycle",
        "someone on a bike pedalling",
    ),
    "pedestrian": (
        "a pedestrian, a person walking",
        "someone on foot who could give directions",
        "a person crossing the road or walking on the pavement",
    ),
    "traffic cone": ("a traffic cone marking road works or a closed lane",),
    "barrier": ("a barrier that blocks the road",),
}


class Encoder(Protocol):
    """What `NeedMatcher` needs of model/language/minilm.py's `SentenceEncoder`."""

    def encode(self, texts: Sequence[str]) -> np.ndarray: ...  # (n, D) unit rows


@dataclass(frozen=True)
class NeedMatch:
    category: str
    similarity: float  # the best use sentence's cosine similarity with the question
    use: str  # that sentence


class NeedMatcher:
    """Categories that meet the need a question names (see the module docstring)."""

    def __init__(
        self,
        encoder: Encoder,
        uses: dict[str, tuple[str, ...]] | None = None,
        min_similarity: float = MIN_SIMILARITY,
    ) -> None:
        self.encoder = encoder
        self.min_similarity = min_similarity
        table = USES if uses is None else uses
        self._sentences = [s for sentences in table.values() for s in sentences]
        self._owner = [c for c, sentences in table.items() for _ in sentences]
        self._embedded = encoder.encode(self._sentences)  # (S, D) unit rows

    @classmethod
    def load(cls) -> NeedMatcher:
        """The matcher over `USES` with the packaged MiniLM encoder (one per process)."""
        global _SHARED
        with _LOCK:
            if _SHARED is None:
                from model.language.minilm import SentenceEncoder

                _SHARED = cls(SentenceEncoder.load())
            return _SHARED

    def scores(self, question: str) -> list[NeedMatch]:
        """Every category's best use sentence for `question`, best first."""
        if not question.strip():
            return []
        q = self.encoder.encode([question])[0]  # (D,)
        similarity = self._embedded @ q  # (S,)
        best: dict[str, NeedMatch] = {}
        for i in np.argsort(-similarity, kind="stable"):
            category = self._owner[i]
            if category not in best:
                best[category] = NeedMatch(category, float(similarity[i]), self._sentences[i])
        return list(best.values())

    def match(self, question: str) -> list[NeedMatch]:
        """The categories whose use meets the need in `question` (at least `min_similarity`),
        best first; [] when it names no need this table knows. The answer takes the first of
        them the image has (a van for the furniture on a street, though a box scores higher).
        A question asking "who" asks for a person (`PEOPLE`): "who is riding a bicycle?" is
        the cyclist, not the bicycle."""
        found = [m for m in self.scores(question) if m.similarity >= self.min_similarity]
        if WHO.match(question):
            return [m for m in found if m.category in PEOPLE]
        return found

    def choose(self, question: str, present: Sequence[str]) -> NeedMatch | None:
        """The best-matching category among those `present` in the image, or None."""
        return next((m for m in self.match(question) if m.category in present), None)


_SHARED: NeedMatcher | None = None
_LOCK = threading.Lock()
