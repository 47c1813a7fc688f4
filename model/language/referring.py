"""Captions → referring expressions: which category, and what singles the object out (issue 23).

DESIGN section 9: a caption names a category in any word a person would use for it and may add a
relation to the camera or the image, a relation to another object, or a colour:

    "the second car from the left"          category car, relation left, ordinal 2
    "the closest person to us"              category pedestrian, relation nearest
    "the white van right of the lorry"      category van, colour white,
                                            anchor_relation right_of, anchor (category truck)
    "the one furthest away"                 category None, relation farthest

The parser reads words, not a grammar: the text is split into lower-case words, ordinals
("second", "2nd", "2") become numbers, a relation to another object ("left of", "behind", "next
to") splits the caption into the object's words and the anchor's (the anchor is parsed the same
way), then relation and colour phrases are found by a broad lexicon of paraphrases and taken out,
and the category is the first known noun left (`model/language/vocabulary.py`; adjacent nouns are
read as one compound by its last noun: "the orange car" is a car). When no known noun is left, the
remaining content words go to `category_of`, whose MiniLM encoder maps an unknown noun to a known
one. "Nearest to the camera / closest to us" is the camera relation, not an anchor.

Relations (`RELATIONS`): nearest, farthest (3D distance), left, right (the k-th from that side;
leftmost is ordinal 1), middle, largest, smallest (3D volume), tallest, shortest (3D height),
top, bottom (image rows). Relations to another object (`ANCHOR_RELATIONS`): left_of, right_of,
in_front_of, behind, next_to, far_from, above, below.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from model.language.vocabulary import category_of, find_nouns, head_noun, words_of

RELATIONS = (
    "nearest",
    "farthest",
    "left",
    "right",
    "middle",
    "largest",
    "smallest",
    "tallest",
    "shortest",
    "top",
    "bottom",
)
ANCHOR_RELATIONS = (
    "left_of",
    "right_of",
    "in_front_of",
    "behind",
    "next_to",
    "far_from",
    "above",
    "below",
    "between",
)
COLOURS = ("red", "orange", "yellow", "green", "blue", "purple", "pink", "brown")
COLOURS += ("black", "white", "grey")


@dataclass(frozen=True)
class ReferringExpression:
    """What a caption asks for. `relation` is one of RELATIONS or None; `ordinal` is its k (the
    k-th from the left, the k-th nearest; 1 for leftmost, nearest); `anchor` is the other object
    of `anchor_relation` (one of ANCHOR_RELATIONS)."""

    text: str
    category: str | None
    noun: str | None = None  # the caption's words that named the category
    relation: str | None = None
    ordinal: int = 1
    colour: str | None = None
    anchor_relation: str | None = None
    anchor: ReferringExpression | None = None
    side: str | None = None  # "left" / "right": a depth or size relation within that half
    anchor2: ReferringExpression | None = None  # "between" the anchor and this one

    def said(self) -> str:
        """The object in the caption's words ("the nearest car", "the 2nd van"); "the
        <category>" where they name no more than it."""
        words = re.sub(r"#(\d+)", lambda m: ordinal_word(int(m.group(1))), self.text).strip()
        if self.relation is None and self.colour is None and self.anchor is None:
            return f"the {self.category or 'object'}"
        return words if words.startswith(("the ", "a ", "an ")) else f"the {words}"

    def expressions(self) -> list[ReferringExpression]:
        """This expression and every object it is relative to, its anchors' anchors too."""
        out: list[ReferringExpression] = [self]
        for other in (self.anchor, self.anchor2):
            if other is not None:
                out += other.expressions()
        return out

    def describe(self) -> str:
        """The relation in words, for a response's explanation ("2nd from the left")."""
        parts = []
        if self.relation is not None:
            side = self.relation in ("left", "right")
            if self.ordinal == 1:
                parts.append(f"{self.relation}most" if side else self.relation)
            else:
                k = ordinal_word(self.ordinal)
                parts.append(f"{k} from the {self.relation}" if side else f"{k} {self.relation}")
        if self.side is not None:
            parts.append(f"on the {self.side}")
        if self.colour is not None:
            parts.append(self.colour)
        if self.anchor_relation == "between" and self.anchor is not None and self.anchor2:
            parts.append(f"between {self.anchor.said()} and {self.anchor2.said()}")
        elif self.anchor_relation is not None and self.anchor is not None:
            parts.append(f"{self.anchor_relation.replace('_', ' ')} {self.anchor.said()}")
        return ", ".join(parts) if parts else "the only one named"


def ordinal_word(k: int) -> str:
    """1 → "1st", 2 → "2nd", 11 → "11th", 22 → "22nd"."""
    suffix = {1: "st", 2: "nd", 3: "rd"}.get(k % 10 if k % 100 not in (11, 12, 13) else 0, "th")
    return f"{k}{suffix}"


# --- lexicon -------------------------------------------------------------------------------------

_ORDINAL_WORDS = {
    "first": 1, "second": 2, "third": 3, "fourth": 4, "fifth": 5, "sixth": 6, "seventh": 7,
    "eighth": 8, "ninth": 9, "tenth": 10, "eleventh": 11, "twelfth": 12,
}  # fmt: skip
_CARDINAL_WORDS = {
    "one": 1, "two": 2, "three": 3, "four": 4, "five": 5, "six": 6, "seven": 7, "eight": 8,
    "nine": 9, "ten": 10,
}  # fmt: skip
_ORDINAL_DIGITS = re.compile(r"^(\d{1,2})(?:st|nd|rd|th)?$")

# Camera words: "nearest to the camera" is a relation to the viewer, not to an object.
_VIEWER = (
    r"(?:the )?(?:camera|cameras|us|me|you|viewer|observer|photographer|lens|ego car|our car"
    r"|car we are in|ego vehicle|ego|our vehicle|my car|my vehicle)"
)

_NEAR = r"(?:nearest|closest|nearer|closer|most near|least far|least distant)"
_FAR = r"(?:farthest|furthest|farther|further|most distant|most far|remotest|least near)"

# (relation, pattern) in priority order; patterns run over the words joined by single spaces,
# ordinals already written "#k".
_RELATION_PATTERNS: tuple[tuple[str, str], ...] = (
    # "at the greatest distance", "the shortest distance away": depth, not size
    (
        "farthest",
        r"(?:at )?(?:the )?(?:greatest|largest|biggest|longest|maximum|max|furthest|farthest)"
        r" (?:distance|range)",
    ),
    (
        "nearest",
        r"(?:at )?(?:the )?(?:shortest|smallest|least|minimum|min|closest|nearest)"
        r" (?:distance|range)",
    ),
    # "furthest to the left", "closest to the left edge": a side, not a depth: before the depth
    (
        "left",
        rf"(?:far|furthest|farthest|extreme|most|{_NEAR}) (?:to the |on the )?left"
        r"(?: edge| side| border| end| margin)?",
    ),
    ("right", rf"{_NEAR} (?:to the |on the )?right(?: edge| side| border| end| margin)?"),
    ("right", r"(?:far|furthest|farthest|extreme|most) (?:to the |on the )?right"),
    ("nearest", rf"{_NEAR}(?P<keep> \w+)?(?: to| from)? {_VIEWER}"),
    ("farthest", rf"{_FAR}(?P<keep2> \w+)?(?: away)? from {_VIEWER}"),
    ("nearest", rf"in front of {_VIEWER}|right in front(?! of)|in (?:the )?front(?! of)"),
    ("nearest", r"at the (?:very )?front(?! of)|in the foreground|foreground|frontmost|front most"),
    ("nearest", rf"foremost|{_NEAR}|near(?:by)?(?= (?:one|#|$))|ahead(?! of)|ahead of {_VIEWER}"),
    (
        "farthest",
        rf"{_FAR}|far (?:away|off|back)|in the (?:far )?distance|distant|in the background",
    ),
    (
        "farthest",
        r"background|(?:at|in) the (?:very )?back(?! of)|(?:at|in) the rear(?! of)|deepest|far end"
        r"|rear ?most|back ?most|hindmost|rear(?! of)",
    ),
    (
        "left",
        r"left ?most|most (?:to the )?left|(?:far|furthest|farthest|extreme) (?:to the )?left",
    ),
    ("left", r"(?:on|to|at|in) the (?:far |very )?left(?: hand)?(?: side| end| edge)?(?! of)"),
    ("left", r"left(?: hand)?(?: side)?(?! of)"),
    (
        "right",
        r"right ?most|most (?:to the )?right|(?:far|furthest|farthest|extreme) (?:to the )?right",
    ),
    ("right", r"(?:on|to|at|in) the (?:far |very )?right(?: hand)?(?: side| end| edge)?(?! of)"),
    (
        "right",
        r"right(?: hand)?(?: side)?(?! of| (?:in|next|behind|beside|by|at|there|here|now|near|"
        r"under|above|on|over|up|down|across|along|away|outside|inside)\b)",
    ),
    ("middle", r"in the (?:very )?(?:middle|cent(?:er|re))(?! of)|(?:middle|cent(?:er|re))(?! of)"),
    (
        "middle",
        r"cent(?:er|re) ?most|central|midmost|in between|mid"
        r"|between the (?:other )?(?:others|ones|rest|two|#\d+|\w+s)(?: \w+s)?",
    ),
    ("nearest", r"front(?! of)|lead(?:ing)?(?= (?!of)\w)"),
    ("largest", r"largest|biggest|larger|bigger|huge|hugest|giant|massive|large|big"),
    ("smallest", r"smallest|tiniest|littlest|smaller|tinier|tiny|small|little|mini"),
    ("tallest", r"tallest|taller|tall"),
    ("shortest", r"shortest|shorter|short"),
    ("top", r"top ?most|uppermost|upmost|at the (?:very )?top(?! of)|highest|upper|top(?! of)"),
    ("bottom", r"bottom ?most|lowermost|at the (?:very )?bottom(?! of)|lowest|lower|bottom(?! of)"),
)
# k-th from a side: "#2 car from the left", "#3 one from the right", "#2 leftmost".
_KTH_SIDE = re.compile(
    r"#(?P<k>\d+)(?P<mid>(?: [\w#]+){0,4}?) (?:from|on|at|to|starting from|counting from|of) "
    r"(?:the )?(?:very )?(?P<side>left|right)\b"
    r"|#(?P<k2>\d+)(?: \w+)? (?P<side2>left|right) ?most"
    r"|(?:from|counting from|starting from|starting at) (?:the )?(?P<side3>left|right)\b"
    r"(?:(?: [\w#]+){0,4}? #(?P<k3>\d+))?"
)
# A side said beside a depth or size relation ("the nearest car on the left"): that relation
# among the objects on that side of the image.
_WITH_A_SIDE = frozenset({"nearest", "farthest", "largest", "smallest", "tallest", "shortest"})
_SIDE_PHRASE = (
    r"(?:on|to|at|in) the (?:far |very )?(?P<side>left|right)(?: hand)?(?: side| half| end)?(?! of)"
)
# k-th by depth or size: "#2 nearest", "#2 closest one", "#3 largest".
_KTH_RANKED = re.compile(r"#(?P<k>\d+)(?: most)? (?P<word>[a-z]+(?: [a-z]+)?)")

# Relations to another object: (relation, pattern) in priority order; the anchor's words follow.
_ANCHOR_PATTERNS: tuple[tuple[str, str], ...] = (
    ("left_of", r"(?:(?:to|on|at) the )?left(?: hand)?(?: side)? of|leftward of|west of"),
    ("right_of", r"(?:(?:to|on|at) the )?right(?: hand)?(?: side)? of|rightward of|east of"),
    (
        "in_front_of",
        rf"in front of|ahead of|(?:{_NEAR}) to the camera than|(?:{_NEAR}) than|before",
    ),
    (
        "behind",
        rf"behind|in back of|at the back of|at the rear of|beyond|(?:{_FAR}) (?:away )?than|past",
    ),
    ("far_from", rf"far(?: away)? from|(?:{_FAR}) (?:away )?from|away from"),
    (
        "next_to",
        rf"next to|beside|besides|alongside|adjacent to|near to|near|close to|by|neighbou?ring|"
        rf"(?:{_NEAR}) to|(?:{_NEAR})(?= the| a )|with",
    ),
    ("between", r"(?:in )?between"),
    ("above", r"above|on top of|atop|over"),
    ("below", r"below|underneath|under|beneath"),
)

_COLOUR_WORDS: dict[str, str] = {
    **dict.fromkeys(("red", "crimson", "scarlet", "maroon", "burgundy", "reddish"), "red"),
    **dict.fromkeys(("orange", "amber", "orangey"), "orange"),
    **dict.fromkeys(("yellow", "gold", "golden", "mustard", "yellowish"), "yellow"),
    **dict.fromkeys(("green", "olive", "lime", "greenish"), "green"),
    **dict.fromkeys(
        ("blue", "navy", "turquoise", "teal", "cyan", "azure", "bluish", "blueish"), "blue"
    ),
    **dict.fromkeys(("purple", "violet", "lilac", "lavender", "magenta"), "purple"),
    **dict.fromkeys(("pink", "rose", "pinkish"), "pink"),
    **dict.fromkeys(("brown", "tan", "beige", "bronze", "brownish", "wooden"), "brown"),
    **dict.fromkeys(("black", "dark", "blackish"), "black"),
    **dict.fromkeys(("white", "cream", "ivory", "whitish"), "white"),
    **dict.fromkeys(("grey", "gray", "silver", "silvery", "greyish", "grayish"), "grey"),
}
_COLOUR_MODIFIER = r"(?:(?:light|dark|bright|pale|deep|navy|sky|royal|metallic) )?"
_COLOUR = re.compile(
    rf"\b{_COLOUR_MODIFIER}(?P<c>{'|'.join(sorted(_COLOUR_WORDS, key=len, reverse=True))})"
    r"(?: ?(?:coloured|colored|painted|ish))?\b"
)
# Words that name no object: left out of the words an unknown noun is looked for in.
_FUNCTION_WORDS = frozenset(
    """\
    a an the one ones that which who is are was be being it its this these those there here of
    to in on at from with and or but as than then please find show me locate where give point
    select pick choose get see look looking for i we you want need can could would should tell
    what object thing item something stuff standing parked sitting walking moving waiting
    located placed positioned seen visible shown image picture photo frame scene view side
    most very just only single all other others any some two three four both each car's s
    counting starting away up down
    """.split()  # noqa: SIM905 (a word list reads better as text)
)


def _ordinals(words: list[str]) -> list[str]:
    """Ordinal words and digits written "#k" ("second" → "#2", "2nd" → "#2", "number two" →
    "#2")."""
    out: list[str] = []
    for i, word in enumerate(words):
        if out[-1:] == ["number"] and (word in _CARDINAL_WORDS or word.isdigit()):
            out[-1] = f"#{_CARDINAL_WORDS.get(word) or int(word)}"
        elif word in _ORDINAL_WORDS:
            out.append(f"#{_ORDINAL_WORDS[word]}")
        elif (
            word in _CARDINAL_WORDS
            and _CARDINAL_WORDS[word] > 1
            and words[i + 1 : i + 2] == ["from"]
        ):
            out.append(f"#{_CARDINAL_WORDS[word]}")  # "the car two from the left"
        elif (m := _ORDINAL_DIGITS.match(word)) and (
            word[-1].isalpha() or (i + 1 < len(words) and words[i + 1] in ("from", "one"))
        ):
            out.append(f"#{int(m.group(1))}")  # "2nd", or a bare "2" before "from"/"one"
        else:
            out.append(word)
    return out


def _search(pattern: str, text: str) -> re.Match[str] | None:
    return re.search(rf"(?:^| )(?:{pattern})(?= |$)", text)


def _cut(text: str, m: re.Match[str]) -> str:
    """`text` without the match, single-spaced."""
    return " ".join((text[: m.start()] + " " + text[m.end() :]).split())


def _split_anchor(text: str) -> tuple[str, str | None, str | None]:
    """(the object's words, the anchor relation, the anchor's words) of a caption."""
    best: tuple[int, str, re.Match[str]] | None = None
    for relation, pattern in _ANCHOR_PATTERNS:
        for m in re.finditer(rf"(?:^| )(?:{pattern}) (?P<rest>.+)$", text):
            rest = m.group("rest")
            if re.match(rf"{_VIEWER}(?: |$)", rest) and relation in ("next_to", "in_front_of"):
                continue  # "nearest to the camera", "in front of us": the camera relation
            if re.match(rf"{_VIEWER}(?: |$)", rest) and relation == "far_from":
                continue  # "farthest from the camera"
            if relation == "between" and not _two_objects(rest):
                continue  # "between the others": the middle, no two objects named
            if not _names_an_object(rest):
                continue  # "right in front", "near the edge": no object after it
            if best is None or m.start() < best[0]:
                best = (m.start(), relation, m)
            break
    if best is None:
        return text, None, None
    _, relation, m = best
    head = text[: m.start()].strip()
    return head, relation, m.group("rest").strip()


def _two_objects(words: str) -> tuple[str, str] | None:
    """The two objects' words of "<A> and <B>", where both name an object."""
    first, said, second = words.partition(" and ")
    if said and _names_an_object(first) and _names_an_object(second):
        return first.strip(), second.strip()
    return None


def _names_an_object(words: str) -> bool:
    content = [w for w in words.split() if w not in _FUNCTION_WORDS and not w.startswith("#")]
    return bool(find_nouns(content)) or bool(content and category_of(" ".join(content[:3])))


def _ranked_word(words: str) -> bool:
    """Whether `words` hold a depth or size word ("nearest", "largest"): "the #2 nearest car on
    the left" counts by depth, not from the left."""
    return any(
        _search(pattern, words) is not None
        for relation, pattern in _RELATION_PATTERNS
        if relation in _WITH_A_SIDE
    )


def _relation(text: str) -> tuple[str | None, int, str]:
    """(relation, ordinal, the text without the relation's words)."""
    if (m := _KTH_SIDE.search(text)) is not None and not _ranked_word(m.group("mid") or ""):
        side = m.group("side") or m.group("side2") or m.group("side3")
        k = m.group("k") or m.group("k2") or m.group("k3") or "1"
        rest = " ".join((text[: m.start()] + (m.group("mid") or "") + text[m.end() :]).split())
        k_alone = re.search(r"#(\d+)", rest)
        if m.group("k3") is None and m.group("side3") is not None and k_alone is not None:
            k, rest = k_alone.group(1), _cut(rest, k_alone)  # "from the left, the #2 car"
        return side, int(k), rest
    for m in _KTH_RANKED.finditer(text):
        for relation, pattern in _RELATION_PATTERNS:
            if relation in ("left", "right"):
                continue
            if (r := _search(pattern, m.group("word"))) is not None and r.start() == 0:
                end = m.start("word") + r.end()
                return (
                    relation,
                    int(m.group("k")),
                    " ".join((text[: m.start()] + text[end:]).split()),
                )
    for relation, pattern in _RELATION_PATTERNS:
        if (m := _search(pattern, text)) is not None:
            kept = m.groupdict().get("keep") or m.groupdict().get("keep2") or ""
            rest = re.sub(r"#\d+", " ", text[: m.start()] + kept + " " + text[m.end() :])
            return relation, 1, " ".join(rest.split())
    return None, 1, text


def _adjective(after: list[str]) -> bool:
    """Whether a word followed by `after` stands before a noun ("orange car", "orange one")."""
    if after[:1] in (["one"], ["coloured"], ["colored"]):
        return True
    found = find_nouns(after[:4])
    return bool(found) and found[0].start == 0


def _colour(text: str) -> tuple[str | None, str]:
    """(colour name, the text without the colour's words); "orange" alone before no other noun
    is the fruit, not a colour."""
    for m in _COLOUR.finditer(text):
        after = text[m.end() :].split()
        if m.group("c") == "orange" and not _adjective(after):
            continue  # an orange that no noun follows is the fruit
        return _COLOUR_WORDS[m.group("c")], _cut(text, m)
    return None, text


def _category(text: str) -> tuple[str | None, str | None]:
    """(category, the words that named it) of what is left of a caption."""
    words = [w for w in text.split() if not w.startswith("#")]
    head = head_noun(words)  # adjacent nouns are a compound named by its last noun
    if head is not None:
        return head.category, head.text
    content = [w for w in words if w not in _FUNCTION_WORDS]
    if not content:
        return None, None
    phrase = " ".join(content[-3:])  # the head of a noun phrase is its last word
    category = category_of(phrase)
    if category is None and len(content) > 1:
        phrase = content[-1]
        category = category_of(phrase)
    return (category, phrase) if category is not None else (None, None)


# "of the picture", "in this image": the frame itself, not an object in it.
_IN_IMAGE = re.compile(
    r"\b(?:of|in|within|from|across) (?:the|this|that) "
    r"(?:picture|image|photo|photograph|frame|scene|view|shot)\b"
)


# "from left to right, the second car", "reading right to left": counted from the first side.
_READING_ORDER = re.compile(r"\b(?:from )?(?:the )?(left|right) to (?:the )?(?:right|left)\b")


def parse_caption(text: str) -> ReferringExpression:
    """The referring expression of a caption (see the module docstring). Never raises on text:
    a caption with no category in it gets `category=None`."""
    if not isinstance(text, str):
        raise TypeError(f"caption must be a str, got {type(text).__name__}")
    words = _ordinals(words_of(text))
    joined = " ".join(_IN_IMAGE.sub(" ", " ".join(words)).split())
    joined = _READING_ORDER.sub(r"from the \1", joined)
    return _parse(text, _counted_from_the_end(joined), depth=0)


# "second to last", "next to last", "penultimate", "last but one": the 2nd counted from the end.
_FROM_THE_END = re.compile(
    r"(?<!\S)(?:#2 to last|next to last|penultimate|last but one|one before (?:the )?last)\b"
)
# "the #k last car from the left": the k-th from the other side; "on the left": that side.
_LAST_SIDE = re.compile(
    r"(?:#(?P<k>\d+) )?last(?P<mid>(?: [\w#]+){0,4}?) (?P<how>from|on|at|to) (?:the )?"
    r"(?P<side>left|right)\b"
)


def _counted_from_the_end(text: str) -> str:
    """Counting from the end written as counting from a side: "the second to last car from the
    left" is "the #2 car from the right", "the last car on the left" "the #1 car from the left"."""
    text = _FROM_THE_END.sub("#2 last", text)
    m = _LAST_SIDE.search(text)
    if m is None:
        return text
    side = m.group("side")
    if m.group("how") == "from":
        side = "right" if side == "left" else "left"
    said = f"#{m.group('k') or 1}{m.group('mid')} from the {side}"
    return text[: m.start()] + said + text[m.end() :]


def _parse(text: str, joined: str, depth: int) -> ReferringExpression:
    head, anchor_relation, anchor_text = (
        _split_anchor(joined) if depth < 2 else (joined, None, None)
    )
    if anchor_relation is not None:  # "right next to", "just behind": intensifiers, not sides
        head = re.sub(r"(?: (?:right|just|directly|immediately|straight))+$", "", head)
    relation, ordinal, head = _relation(head)
    # "the first car", "the second pedestrian", "the last car": counted from us, as a queue is
    if relation is None and (m := _search(r"(?:#(?P<k>\d+) )?last", head)) is not None:
        relation, ordinal, head = "farthest", int(m.group("k") or 1), _cut(head, m)
    elif relation is None and (m := _search(r"#(?P<k>\d+)", head)) is not None:
        relation, ordinal, head = "nearest", int(m.group("k")), _cut(head, m)
    side = None
    if relation in _WITH_A_SIDE and (m := _search(_SIDE_PHRASE, head)) is not None:
        side, head = m.group("side"), _cut(head, m)  # "the nearest car on the left"
    colour, head = _colour(head)
    category, noun = _category(head)
    anchor = anchor2 = None
    if anchor_relation == "between" and anchor_text is not None:
        first, second = _two_objects(anchor_text) or (anchor_text, anchor_text)
        anchor = _parse(first, first, depth + 1)
        anchor2 = _parse(second, second, depth + 1)
    elif anchor_relation is not None and anchor_text is not None:
        anchor = _parse(anchor_text, anchor_text, depth + 1)
    return ReferringExpression(
        text=text,
        category=category,
        noun=noun,
        relation=relation,
        ordinal=ordinal,
        colour=colour,
        anchor_relation=anchor_relation if anchor is not None else None,
        anchor=anchor,
        side=side,
        anchor2=anchor2,
    )
