"""Questions about a scene, parsed into what they ask and which objects they ask it about.

DESIGN section 9: a question about the scene is answered from the grounded 3D boxes. This module
only reads the words; it knows nothing of images or boxes. `parse_question(text)` returns a
`Question`: its `kind` (what is asked: a distance, a height, a comparison, a count, ...) and the
objects it names as `ObjectRef`s, each either a caption ("the second car from the left", for the
caption parser, model/language/referring.py) or a reference back to an earlier turn's object
("it", "that one", "the other one", "the one behind it").

Kinds, with the objects they take:

    distance (A)         how far away is A / what is the distance to A / how many metres to A
    distance_between (A, B)  how far is A from B / distance between A and B / how far apart ...
    depth (A)            what depth is A at / how deep in the scene is A
    height | width | length | size (A)   how tall / wide / long / big is A, its dimensions
    closer | farther (A, B)  is A closer to the camera than B / which is nearer, A or B
    bigger | taller (A, B)   is A bigger / taller than B ("smaller" / "shorter": B and A swapped)
    left_of | right_of | in_front | behind (A, B)   is A to the left of / in front of B
    count (A)            how many As are there
    exists (A)           is there an A / can you see any As
    orientation (A)      which way is A facing / where is A heading
    facing_camera (A)    is A facing the camera / towards me
    locate (A)           where is A
    open (A)             what is the nearest object / what is on the left (A names no category)
    need ()              anything else: a need ("where can I lie down?"), for model/language/needs.py

A question with no question of its own ("and the van?", "what about the other one?") repeats the
previous question's kind about new objects: `Question.elliptical` is set and `parse_question`
takes the previous `Question` to fill it in.
"""

# ruff: noqa: E501  (the question forms below are a table: one regular expression a row)
from __future__ import annotations

import re
from dataclasses import dataclass, field, replace
from typing import Literal

QuestionKind = Literal[
    "distance",
    "distance_between",
    "depth",
    "height",
    "width",
    "length",
    "size",
    "closer",
    "farther",
    "bigger",
    "taller",
    "left_of",
    "right_of",
    "in_front",
    "behind",
    "count",
    "exists",
    "orientation",
    "facing_camera",
    "locate",
    "open",
    "need",
]
# Kinds about two objects; the rest are about one (need: none).
PAIR_KINDS = frozenset(
    {
        "distance_between",
        "closer",
        "farther",
        "bigger",
        "taller",
        "left_of",
        "right_of",
        "in_front",
        "behind",
    }
)
# Comparisons answered with "Yes" / "No" (or, asked as "which ...", with the object).
YES_NO_KINDS = (PAIR_KINDS - {"distance_between"}) | {"exists", "facing_camera"}
Pronoun = Literal["it", "other"]
Relation = Literal["behind", "in_front", "left_of", "right_of", "next_to"]


@dataclass(frozen=True)
class ObjectRef:
    """One object a question names.

    `caption`: the words that name it ("the nearest car"), for the caption parser; None when it
    is only a reference back. `pronoun`: "it" (the earlier turn's object: it, that one, this
    one) or "other" (the other one); with a `relation` the object is the one in that relation to
    the pronoun's object ("the one behind it": pronoun "it", relation "behind")."""

    caption: str | None = None
    pronoun: Pronoun | None = None
    relation: Relation | None = None

    def __post_init__(self) -> None:
        if self.caption is None and self.pronoun is None:
            raise ValueError("an ObjectRef needs a caption or a pronoun")


@dataclass(frozen=True)
class Question:
    """What a question asks (`kind`) about which objects, in the order the question names them.

    `which`: a comparison asked as a choice ("which is closer, A or B?") is answered with the
    object, not Yes / No. `elliptical`: the question was only a new object ("and the van?")."""

    kind: QuestionKind
    objects: tuple[ObjectRef, ...] = ()
    text: str = ""
    which: bool = False
    elliptical: bool = False
    plural: bool = field(default=False, compare=False)  # "how many cars", "are there any buses"
    sides: bool = False  # "is A on the left or the right of B?": answered with the side


# ---- words -----------------------------------------------------------------------------------

# Spoken references to an earlier turn's object, longest first.
_IT = ("that one", "this one", "the same one", "that object", "this object", "it", "that", "this")
_OTHER = ("the other one", "the other", "the second one", "the other object")
_RELATIONS: dict[str, Relation] = {
    "behind": "behind",
    "in back of": "behind",
    "farther back than": "behind",
    "in front of": "in_front",
    "ahead of": "in_front",
    "before": "in_front",
    "to the left of": "left_of",
    "left of": "left_of",
    "on the left of": "left_of",
    "to the right of": "right_of",
    "right of": "right_of",
    "on the right of": "right_of",
    "next to": "next_to",
    "beside": "next_to",
    "near": "next_to",
}
_CAMERA = (
    r"(?:the camera|the viewer|the observer|me|us|you|here|the car i am in|"
    r"my position|our position|the ego(?: car| vehicle)?|this point|where i am|where we are|"
    r"where i stand|where we stand|my location|our location)"
)
# Words before or after the object that carry no meaning for it.
_TAIL = re.compile(
    r"(?:,?\s*(?:please|roughly|approximately|about|exactly|in (?:metres|meters|m)|"
    r"in total|right now|at the moment|in this (?:image|picture|photo|scene|frame|view)|"
    r"in the (?:image|picture|photo|scene|frame|view)|here|there|from (?:here|there)|"
    r"do you think|would you say|would you guess|from " + _CAMERA + r"|to " + _CAMERA + r"|"
    r"away|off|approx|located|situated|positioned|placed|standing|parked|sitting|"
    r"off the ground|from (?:the )?ground(?: to (?:its|the) top| up)?|is|are|does|do|from (?:the )?(?:viewer's|camera's|my|our|your) "
    r"(?:perspective|point of view|viewpoint|view|side)))+$"
)
_LEAD = re.compile(
    r"^(?:(?:and|so|ok|okay|now|then|well|also|hey|please|tell me|can you tell me|could you "
    r"tell me|do you know|i wonder|i'd like to know|i would like to know|roughly|approximately|"
    r"about|exactly|quickly|guess|estimate|give me|let me know|"
    r"(?:can|could|would|will) you(?: please)? (?:tell me|estimate|guess|say|give me|work out)|"
    r"in (?:meters|m|feet)|give|state|provide|report|"
    r"from (?:my|our|the camera's) (?:viewpoint|point of view|perspective|view)|"
    r"from (?:here|where i am|where we are)|seen from (?:here|the camera)|"
    r"(?:looking at|judging (?:by|from)|based on|according to|in) (?:the|this) "
    r"(?:image|picture|photo|scene|frame)|measure|calculate|compute|determine|"
    r"(?:if|when|as) (?:i am|i'm|we are|we're|you are|you're|i|we|you) (?:look|looking) at "
    r"(?:the|this) (?:scene|image|picture|photo|frame|view))[, ]+)+"
)

_END = re.compile(
    r"(?:,?\s+(?:please|roughly|approximately|approx|exactly|more or less|do you think|"
    r"would you say|would you guess|if you can|in meters|in m))+$"
)
_HEDGE = re.compile(
    r"^(?P<wh>how (?:far(?: away| off)?|tall|high|wide|long|big|large|close|deep)|where|what size)"
    r" (?:would you say|do you think|would you guess|do you reckon|would you estimate) "
)
_TOPIC = re.compile(r"(?P<o>(?:the|that|this) [^,]+), (?P<q>(?:how|what|where|is|are|does|do) .+)")
_MODAL = re.compile(r"^(?:would|will|might|could) (?P<o>(?:the|that|this|it|a|an)\b.*?) be ")
_INDIRECT = re.compile(
    r"(?P<wh>how (?:far(?: away| off)?|tall|high|wide|long|big|large|close|deep)|where|"
    r"which way|what direction|what size)\s+(?P<rest>(?:the|that|this|it|a|an)\b.*?)\s+(?P<be>is|are)"
    r"(?P<tail> .+)?"
)


def normalise(text: str, lead: bool = True) -> str:
    """Lower case, curly quotes straightened, spaces collapsed, end punctuation and filler words
    dropped; with `lead`, openers too ("so, tell me ...")."""
    text = text.replace("\u2019", "'").replace("\u2018", "'").lower()
    text = re.sub(r"\s+", " ", text).strip()
    text = re.sub(r"[?!.\s]+$", "", text)
    text = text.replace("what's", "what is").replace("how's", "how is")
    text = text.replace("where's", "where is").replace("who's", "who is")
    text = text.replace("what're", "what are").replace("isn't", "is not")
    text = text.replace("metres", "meters")
    text = _END.sub("", text).strip()
    text = re.sub(r",\s*(?:roughly|approximately|about|more or less|exactly)\s*,\s*", " ", text)
    text = text.replace("left-hand", "left hand").replace("right-hand", "right hand")
    text = re.sub(
        r"\b(?:any|much|a bit|a little|slightly) (closer|nearer|farther|further)\b", r"\1", text
    )
    # "less far away than" is closer, "less close than" farther
    text = re.sub(r"\bless (?:far(?: away| off)?|distant)\b", "closer", text)
    text = re.sub(r"\bless (?:close|near)\b", "farther", text)
    # "left of the truck or right of it": the alternative adds nothing to the yes / no
    text = re.sub(
        r",? or (?:to the |on the )?(?:right|left)(?: hand side)? of (?:it|them)$", "", text
    )
    text = re.sub(
        r"\b(?:approximate|estimated|rough|exact|precise) (distance|height|depth|size|width|length)",
        r"\1",
        text,
    )
    if not lead:
        return text
    text = _LEAD.sub("", text).strip()
    # "the van, how far away is it": the object named first, then asked about as "it"
    topic = _TOPIC.fullmatch(text)
    if topic is not None and re.search(r"\b(?:it|they)\b", topic.group("q")):
        text = re.sub(r"\b(?:it|they)\b", topic.group("o"), topic.group("q"), count=1)
    # "would the van be left of the truck": the modal out, the question in the present
    text = _MODAL.sub(r"is \g<o> ", text)
    # "how tall would you say the truck is": the hedge out, an indirect question left
    text = _HEDGE.sub(r"\g<wh> ", text)
    # An indirect question ("(tell me) how tall the lamp is") in the direct order.
    indirect = _INDIRECT.fullmatch(text)
    if indirect is not None:
        text = f"{indirect.group('wh')} {indirect.group('be')} {indirect.group('rest')}"
        text += indirect.group("tail") or ""
    return text


def object_ref(words: str) -> ObjectRef:
    """The `ObjectRef` for the words that name one object ("the nearest car", "it", "the one
    behind it", "the other one")."""
    words = _TAIL.sub("", words.strip(" ,")).strip(" ,")
    words = re.sub(r"^(?:of|to|for|from)\s+", "", words)
    if words in _IT:
        return ObjectRef(pronoun="it")
    if words in _OTHER:
        return ObjectRef(pronoun="other")
    possessive = re.fullmatch(
        r"(?:the (?:one|object|thing)|the (?P<noun>[a-z ]+?)|one)\s+(?:to|on|at) its\s+"
        r"(?P<side>left|right)(?: side| hand side)?",
        words,
    )
    if possessive:  # "the car to its left": left of it
        noun = possessive.group("noun")
        return ObjectRef(
            caption=None if noun is None else f"the {noun}",
            pronoun="it",
            relation="left_of" if possessive.group("side") == "left" else "right_of",
        )
    for said, relation in sorted(_RELATIONS.items(), key=lambda kv: -len(kv[0])):
        found = re.fullmatch(
            r"(?:the (?:one|object|thing)|the (?P<noun>[a-z ]+?)|one)\s+"
            + re.escape(said)
            + r"\s+(?P<anchor>it|that one|this one|that|this|them)",
            words,
        )
        if found:
            noun = found.group("noun")
            return ObjectRef(
                caption=None if noun is None else f"the {noun}", pronoun="it", relation=relation
            )
    return ObjectRef(caption=words)


def _two(first: str, second: str) -> tuple[ObjectRef, ObjectRef]:
    return object_ref(first), object_ref(second)


# ---- the question forms ------------------------------------------------------------------------

# Each form: (kind, pattern); named groups a / b are the objects. Tried in order: the first that
# matches the whole normalised question wins, so the more specific forms come first.
_O = r"(?P<a>.+?)"
_P = r"(?P<b>.+?)"
_BE = r"(?:is|are|was|'s|s)"
_FAR = r"(?:far(?: away| off| out| ahead| in front)?|distant)"
_CLOSER = r"(?:closer|nearer|more near)"
_FARTHER = r"(?:farther|further|more distant)(?: away| off| back)?"
# "from the left" ends an ordinal ("the second car from the left"), it names no second object.
_NOT_OBJECT = rf"(?:{_CAMERA}|the (?:left|right|front|back|far left|far right)(?: side| end)?)"
# "to the left of it" places the object ("the car to the left of it"), it is not a second one.
_SIDE_OF = r"the (?:left|right)(?: side| hand side)? of "
_TO_CAMERA = r"(?:\s+(?:to|from)\s+" + _CAMERA + r")?"
_BIGGER = r"(?:bigger|larger|greater|huger|more massive)"
_SMALLER = r"(?:smaller|tinier|littler|less big)"
_TALLER = r"(?:taller|higher)"
_SHORTER = r"(?:shorter|lower|less tall)"
_LEFT = (
    r"(?:to the left of|left of|on the left of|on the left(?: hand)? side of|leftward of|"
    r"left from|to the left from)"
)
_RIGHT = (
    r"(?:to the right of|right of|on the right of|on the right(?: hand)? side of|rightward of|"
    r"right from|to the right from)"
)
_FRONT = r"(?:in front of|ahead of|before|nearer the camera than|closer to the camera than)"
_BEHIND = r"(?:behind|in back of|at the back of|beyond|farther back than|further back than)"
_MORE_LEFT = (
    r"(?:(?:more|further|farther) (?:to the )?left|on the left|(?:the )?left ?most|to the left)"
)
_MORE_RIGHT = (
    r"(?:(?:more|further|farther) (?:to the )?right|on the right|(?:the )?right ?most|to the right)"
)
_COMPARED = r"(?:compared (?:to|with)|relative to|in comparison (?:to|with)|versus|vs)"
_POSE = r"(?:stand|sit|appear|lie|seem|look|seem to be|appear to be)"
_METRES = r"(?:meters|m|feet|yards)"
_WHICH = r"which(?: one| object| of (?:them|the two|these|those))?"
_THAT_VERB = r"(?:is|are|does|do|can|could|would|will)"

# A comparison's kind and its word, for the forms that ask it as a choice or "compared to".
_CHOICE_WORDS: tuple[tuple[str, str], ...] = (
    ("left_of", f"(?:placed |positioned |located )?{_MORE_LEFT}"),
    ("right_of", f"(?:placed |positioned |located )?{_MORE_RIGHT}"),
    ("closer", f"{_CLOSER}{_TO_CAMERA}"),
    ("farther", f"{_FARTHER}{_TO_CAMERA}"),
    ("bigger", _BIGGER),
    ("taller", _TALLER),
)

_FORMS: list[tuple[str, str]] = [
    # -- one object's distance said as between the camera and it ("between me and the cyclist")
    (
        "distance",
        rf"(?:(?:what|how much) {_BE} )?the (?:distance|space|gap) between {_CAMERA} and {_O}",
    ),
    (
        "distance",
        rf"(?:(?:what|how much) {_BE} )?the (?:distance|space|gap) between {_O} and {_CAMERA}",
    ),
    ("distance", rf"how {_FAR} apart {_BE} {_CAMERA} and {_O}"),
    ("distance", rf"(?:what|how much) {_BE} the distance from {_CAMERA} to {_O}"),
    ("distance", rf"how much (?:distance|space) {_BE} (?:there )?between {_CAMERA} and {_O}"),
    ("distance", rf"how much (?:distance|space) {_BE} (?:there )?between {_O} and {_CAMERA}"),
    ("distance", rf"how {_FAR} {_BE} it (?:to|until|from here to|from {_CAMERA} to) {_O}"),
    ("distance", rf"how many {_METRES} {_BE} {_O} (?:away )?from {_CAMERA}"),
    ("distance", rf"how {_FAR} {_BE} {_O} from {_CAMERA}"),
    # -- two objects: distance between
    (
        "distance_between",
        rf"(?:what|how much) {_BE} the (?:distance|space|gap|separation) between {_O} and {_P}",
    ),
    ("distance_between", rf"(?:the )?(?:distance|space|gap) between {_O} and {_P}"),
    ("distance_between", rf"how {_FAR} apart {_BE} {_O} and {_P}"),
    ("distance_between", rf"how many {_METRES} (?:apart )?{_BE} {_O} (?:from|and) {_P}(?: apart)?"),
    (
        "distance_between",
        rf"how {_FAR} {_BE} {_O} (?:from|to) (?!{_NOT_OBJECT}(?:$| from | to )|{_SIDE_OF}){_P}",
    ),
    (
        "distance_between",
        rf"what {_BE} the distance (?:from|of) {_O} to (?!{_NOT_OBJECT}$|{_SIDE_OF}){_P}",
    ),
    # -- comparisons asked as a choice ("further right" is a side, not a distance: first)
    ("left_of", rf"{_WHICH} {_BE} {_MORE_LEFT}[,:]? {_O},? or {_P}"),
    ("right_of", rf"{_WHICH} {_BE} {_MORE_RIGHT}[,:]? {_O},? or {_P}"),
    ("in_front", rf"{_WHICH} {_BE} (?:in front|ahead|at the front)[,:]? {_O},? or {_P}"),
    (
        "behind",
        rf"{_WHICH} {_BE} (?:behind|further back|farther back|at the back)[,:]? {_O},? or {_P}",
    ),
    ("closer", rf"{_WHICH} {_BE} {_CLOSER}{_TO_CAMERA}[,:]? {_O},? or {_P}"),
    ("farther", rf"{_WHICH} {_BE} {_FARTHER}{_TO_CAMERA}[,:]? {_O},? or {_P}"),
    ("bigger", rf"{_WHICH} {_BE} {_BIGGER}[,:]? {_O},? or {_P}"),
    ("taller", rf"{_WHICH} {_BE} {_TALLER}[,:]? {_O},? or {_P}"),
    # "is the car on the left or the right of the van?", "which side of the van is the car on?"
    (
        "left_of",
        rf"(?:is|are) {_O} (?:on |to )?(?:the )?left or (?:on |to )?(?:the )?right(?: side| hand side)?"
        rf" of {_P}(?P<sides>)",
    ),
    ("left_of", rf"(?:on )?which side of {_P} {_BE} {_O}(?: on)?(?P<sides>)"),
    # the objects first ("between the car and the van, which is closer?"), "is A or B closer?"
    *(
        (kind, rf"(?:between|of) {_O} and {_P},? {_WHICH}(?P<which>) {_BE} {word}")
        for kind, word in _CHOICE_WORDS
    ),
    *((kind, rf"(?:is|are) {_O} or {_P}(?P<which>) {word}") for kind, word in _CHOICE_WORDS),
    *((kind, rf"(?:is|are) {_O} {word},? or {_P}(?P<which>)") for kind, word in _CHOICE_WORDS),
    # -- yes / no comparisons
    *((kind, rf"(?:is|are) {_O} {word},? {_COMPARED} {_P}") for kind, word in _CHOICE_WORDS),
    *((kind, rf"{_COMPARED} {_P},? (?:is|are) {_O} {word}") for kind, word in _CHOICE_WORDS),
    ("closer", rf"(?:is|are) {_O} {_CLOSER}{_TO_CAMERA} than {_P}"),
    ("closer", rf"(?:is|are) {_O} {_CLOSER} to {_CAMERA} than {_P}(?: is| are)?"),
    ("farther", rf"(?:is|are) {_O} {_FARTHER}{_TO_CAMERA} than {_P}"),
    ("closer", rf"(?:does|do) {_O} (?:{_POSE} )?{_CLOSER}{_TO_CAMERA} than {_P}"),
    ("farther", rf"(?:does|do) {_O} (?:{_POSE} )?{_FARTHER}{_TO_CAMERA} than {_P}"),
    ("closer", rf"(?:is|are) {_O} at a (?:smaller|shorter|lesser) distance{_TO_CAMERA} than {_P}"),
    ("farther", rf"(?:is|are) {_O} at a (?:greater|larger|bigger) distance{_TO_CAMERA} than {_P}"),
    ("farther", rf"(?:is|are) {_O} {_FARTHER} from {_CAMERA} than {_P}(?: is| are)?"),
    ("bigger", rf"(?:is|are) {_O} {_BIGGER} than {_P}"),
    ("smaller", rf"(?:is|are) {_O} {_SMALLER} than {_P}"),
    ("taller", rf"(?:is|are) {_O} {_TALLER} than {_P}"),
    ("taller", rf"(?:does|do) {_O} (?:{_POSE} )?{_TALLER} than {_P}"),
    ("bigger", rf"(?:does|do) {_O} (?:{_POSE} )?{_BIGGER} than {_P}"),
    ("shorter", rf"(?:is|are) {_O} {_SHORTER} than {_P}"),
    ("in_front", rf"(?:is|are) {_O} {_FRONT} {_P}"),
    ("behind", rf"(?:is|are) {_O} {_BEHIND} {_P}"),
    (
        "left_of",
        rf"(?:is|are) {_O} (?:standing |parked |located |placed |positioned |sitting |situated )?{_LEFT} {_P}",
    ),
    (
        "right_of",
        rf"(?:is|are) {_O} (?:standing |parked |located |placed |positioned |sitting |situated )?{_RIGHT} {_P}",
    ),
    (
        "left_of",
        rf"(?:is|are) {_O} (?:further|farther|more) (?:to the )?left than {_P}(?: is| are)?",
    ),
    (
        "right_of",
        rf"(?:is|are) {_O} (?:further|farther|more) (?:to the )?right than {_P}(?: is| are)?",
    ),
    ("left_of", rf"(?:is|are) {_O} (?:on|to|at) {_P}'s left(?: side| hand side)?"),
    ("right_of", rf"(?:is|are) {_O} (?:on|to|at) {_P}'s right(?: side| hand side)?"),
    ("left_of", rf"does {_O} (?:stand|sit|lie|appear) {_LEFT} {_P}"),
    ("right_of", rf"does {_O} (?:stand|sit|lie|appear) {_RIGHT} {_P}"),
    # -- orientation
    (
        "facing_camera",
        rf"(?:is|are) {_O} (?:facing|pointing|turned|oriented|looking|headed|heading) (?:towards? |at )?{_CAMERA}",
    ),
    ("facing_camera", rf"(?:does|do) {_O} (?:face|point (?:at|towards?)|look at) {_CAMERA}"),
    (
        "facing_camera",
        rf"(?:is|are) {_O} (?:facing|pointing|turned|heading|driving) (?:away|away from {_CAMERA})",
    ),
    (
        "orientation",
        rf"(?:which|what) (?:way|direction) {_THAT_VERB} {_O} (?:facing|face|pointing|point|heading|head|headed|going|looking|look|driving|drive|oriented|turned|moving|move)(?: in| to| towards?)?",
    ),
    (
        "orientation",
        rf"(?:in )?(?:which|what) direction {_BE} {_O} (?:facing|pointing|heading|headed|going|oriented|turned|moving)",
    ),
    (
        "orientation",
        rf"where {_BE} {_O} (?:heading|headed|facing|pointing|going|looking)(?: to| towards?)?",
    ),
    ("orientation", rf"how {_BE} {_O} (?:oriented|turned|rotated|angled|positioned)"),
    ("orientation", rf"what {_BE} the (?:orientation|heading|direction|yaw|rotation) of {_O}"),
    ("orientation", rf"what {_BE} {_O}'s? (?:orientation|heading|direction|yaw|rotation)"),
    # -- one object: distance
    ("distance", rf"how {_FAR} {_BE} {_O}(?: from {_CAMERA})?"),
    ("distance", rf"how {_FAR} (?:from {_CAMERA} )?{_BE} {_O}"),
    (
        "distance",
        rf"how {_FAR} {_THAT_VERB} (?:i|we) (?:have to |need to )?(?:go|walk|drive|travel|cycle|ride) (?:to )?(?:reach |get to )?{_O}",
    ),
    ("distance", rf"how many {_METRES} (?:is it |are there )?(?:to|until) {_O}"),
    ("distance", rf"how many {_METRES} (?:away |off |from {_CAMERA} )?{_BE} {_O}"),
    ("distance", rf"how close (?:to|from) {_CAMERA} {_BE} {_O}"),
    ("distance", rf"what (?:distance|range) separates {_CAMERA} (?:from|and) {_O}"),
    ("distance", rf"what (?:distance|range) separates {_O} (?:from|and) {_CAMERA}"),
    (
        "distance",
        rf"(?:what|how much) {_BE} the (?:distance|range) (?:to|of|from {_CAMERA} to|for) {_O}",
    ),
    ("distance", rf"what {_BE} {_O}'s? (?:distance|range)(?: (?:from|to) {_CAMERA})?"),
    ("distance", rf"how many {_METRES} separate {_CAMERA} (?:from|and) {_O}"),
    ("distance", rf"how many {_METRES} separate {_O} (?:from|and) {_CAMERA}"),
    ("distance", rf"(?:at )?what (?:distance|range) {_BE} {_O}(?: at)?"),
    ("distance", rf"(?:the )?(?:distance|range) (?:to|of) {_O}"),
    ("distance", rf"{_O} {_BE} how {_FAR}"),
    ("distance", rf"how close {_BE} {_O}(?: to {_CAMERA})?"),
    # -- depth
    ("depth", rf"(?:what|how much) {_BE} the depth of {_O}"),
    ("depth", rf"what {_BE} {_O}'s? depth"),
    ("depth", rf"(?:at )?what depth {_BE} {_O}(?: at)?"),
    ("depth", rf"how deep (?:in(?:to)? the (?:scene|image|picture|view) )?{_BE} {_O}"),
    ("depth", rf"(?:the )?depth of {_O}"),
    # -- sizes
    ("height", rf"how (?:tall|high) {_BE} {_O}"),
    ("height", rf"how many {_METRES} (?:tall|high) {_BE} {_O}"),
    ("width", rf"how many {_METRES} (?:wide|broad|across) {_BE} {_O}"),
    ("length", rf"how many {_METRES} long {_BE} {_O}"),
    ("height", rf"what height {_BE} {_O}"),
    ("height", rf"what height (?:does|do) {_O} have"),
    ("height", rf"what {_BE} the height of {_O}"),
    ("height", rf"what {_BE} {_O}'s? height"),
    ("height", rf"(?:the )?height of {_O}"),
    ("height", rf"how (?:tall|high) (?:does|do) {_O} (?:stand|measure|reach)"),
    ("width", rf"how (?:wide|broad) {_BE} {_O}"),
    ("width", rf"what {_BE} the (?:width|breadth) of {_O}"),
    ("width", rf"what {_BE} {_O}'s? (?:width|breadth)"),
    ("width", rf"(?:the )?width of {_O}"),
    ("length", rf"how long {_BE} {_O}"),
    ("length", rf"what {_BE} the length of {_O}"),
    ("length", rf"what {_BE} {_O}'s? length"),
    ("length", rf"(?:the )?length of {_O}"),
    ("size", rf"how (?:big|large|huge|small|massive) {_BE} {_O}"),
    ("size", rf"what {_BE} the (?:size|dimensions?|measurements?|extent) of {_O}"),
    ("size", rf"what {_BE} {_O}'s? (?:size|dimensions?|measurements?)"),
    ("size", rf"what size {_BE} {_O}"),
    ("size", rf"(?:the )?(?:size|dimensions?) of {_O}"),
    ("size", rf"how (?:big|large) (?:does|do) {_O} (?:look|seem|measure)"),
    # -- counting and existence
    (
        "count",
        rf"how many {_O} (?:are|is) (?:there|here|visible|in (?:the|this) \w+|in view|present)(?: in (?:the|this) \w+)?",
    ),
    (
        "count",
        rf"how many {_O} (?:can|do) (?:you|i|we) (?:see|count|spot|find)(?: in (?:the|this) \w+)?",
    ),
    ("count", rf"how many {_O} (?:does|do) (?:the|this) \w+ (?:show|contain|have)"),
    ("count", rf"(?:what is the )?number of {_O}"),
    ("count", rf"count (?:the|all the|all) {_O}"),
    ("count", rf"how many {_O}"),
    ("exists", rf"(?:is|are) there (?:any |an? |some )?{_O}"),
    (
        "exists",
        rf"(?:do|can|could) (?:you|i|we) (?:see|spot|find|notice|detect|make out) "
        rf"(?:any |an? |some )?{_O}",
    ),
    (
        "exists",
        rf"(?:does|do) (?:the|this) \w+ (?:show|contain|have|include) (?:any |an? |some )?{_O}",
    ),
    ("exists", rf"(?:is|are) (?:any |an? |some )?{_O} (?:visible|present|in view|in sight)"),
    ("exists", rf"any {_O}"),
    # -- open questions (before locate: "what is on the left")
    (
        "open",
        r"(?:what|which) (?:is|are) (?P<a>(?:the )?(?:nearest|closest|farthest|furthest|biggest|largest|smallest|tallest|leftmost|rightmost|highest|lowest)(?: \w+)?)"
        rf"(?: to {_CAMERA})?(?: (?:in|of) (?:the|this) (?:scene|image|picture|photo|frame|view))?",
    ),
    (
        "open",
        rf"(?:what|which) (?:object|thing) (?:is|are) (?:the )?(?P<a>nearest|closest|farthest|furthest|biggest|largest|smallest|tallest|leftmost|rightmost)(?: to {_CAMERA})?",
    ),
    (
        "open",
        rf"what (?:is|are) (?P<a>(?:on|to|at) the (?:far )?(?:left|right)|in the (?:middle|center|centre)|in front of {_CAMERA}|closest to {_CAMERA}|nearest to {_CAMERA})",
    ),
    (
        "open",
        r"what (?:do|can) you see|what (?:is|are) (?:there|in (?:the|this) \w+)|what objects? (?:are|is) (?:there|here|visible)|describe (?:the|this) (?:scene|image|picture|photo)",
    ),
    # -- locate
    ("locate", rf"where {_BE} {_O}(?: located| standing| parked| placed| positioned| sitting)?"),
    ("locate", rf"where (?:can|do) (?:i|you|we) (?:see|find) {_O}"),
    ("locate", rf"(?:find|show me|locate|point (?:out|to)) {_O}"),
]
# Forms that name the objects in the other order than the kind reads (A smaller than B: B bigger).
_SWAPPED = {"smaller": "bigger", "shorter": "taller"}
_ELLIPSIS = re.compile(
    r"(?:and|what about|how about|and what about|and how about|same for|same question for|"
    r"now|then)\s+(?P<a>.+)"
)
_COMPILED = [(kind, re.compile(pattern)) for kind, pattern in _FORMS]
# "Is there a car in front of the van?" asks whether one exists, not where "there a car" is:
# such questions try the existence forms first.
_THERE = re.compile(r"(?:is|are) there ")
_THERE_FIRST = sorted(_COMPILED, key=lambda form: form[0] != "exists")
# "something to read", "a place to sit": an indefinite thing for a purpose names a need.
_SOMETHING_TO = re.compile(
    r"(?:something|anything|somewhere|someplace|anywhere|a place|some place|an? (?:object|thing)"
    r"|things?)\b(?: \w+)? (?:to|for|that|which|i can|we can)\b"
)
_OPEN_WORDS = {
    "closest": "nearest",
    "furthest": "farthest",
    "largest": "biggest",
}


def parse_question(text: str, previous: Question | None = None) -> Question:
    """The `Question` in `text`; `previous` (the conversation's last question) fills in a
    question that only names new objects ("and the van?"). A question none of the forms reads
    is a `need` (model/language/needs.py decides whether it names one)."""
    if not isinstance(text, str):
        raise ValueError(f"a question must be a str, got {type(text).__name__}")
    said = normalise(text)
    if not said:
        raise ValueError("the question is empty")
    for kind, pattern in _THERE_FIRST if _THERE.match(said) else _COMPILED:
        found = pattern.fullmatch(said)
        if found is None:
            continue
        if kind == "locate" and _SOMETHING_TO.match(found.group("a") or ""):
            break  # "where can I find something to read?": a need, no object named
        return _question(kind, found, text)
    ellipsis = _ELLIPSIS.fullmatch(normalise(text, lead=False))
    if ellipsis is not None and previous is not None and previous.kind != "need":
        return _elliptical(previous, ellipsis.group("a"), text)
    return Question(kind="need", text=text)


def _question(kind: str, found: re.Match[str], text: str) -> Question:
    groups = found.groupdict()
    a, b = groups.get("a"), groups.get("b")
    which = found.re.pattern.startswith("which") or groups.get("which") is not None
    if kind in _SWAPPED:
        assert a is not None and b is not None
        kind, (a, b) = _SWAPPED[kind], (b, a)
    if kind == "open":
        caption = "object" if a is None else f"the {_open_caption(a)} object"
        return Question(kind="open", objects=(ObjectRef(caption=caption),), text=text)
    if b is not None:
        assert a is not None
        sides = groups.get("sides") is not None
        return Question(kind, _two(a, b), text, which=which, sides=sides)  # type: ignore[arg-type]
    assert a is not None
    ref = object_ref(a)
    plural = kind in ("count", "exists") and _looks_plural(a)
    return Question(kind, (ref,), text, plural=plural)  # type: ignore[arg-type]


def _open_caption(words: str) -> str:
    """The relation an open question asks for, as a caption's words ("nearest")."""
    words = re.sub(r"^(?:the|on|to|at|in) (?:the )?", "", words.strip())
    words = re.sub(r"\s+(?:one|object|thing|item)s?$", "", words)
    for said, meant in _OPEN_WORDS.items():
        words = words.replace(said, meant)
    words = re.sub(r"\s+to (?:the camera|me|us|you)$", "", words)
    if words in ("front of me", "front of us", "front of the camera", "nearest to me"):
        return "nearest"
    return {"far left": "leftmost", "far right": "rightmost", "left": "leftmost"}.get(
        words, "rightmost" if words == "right" else words
    )


def _looks_plural(words: str) -> bool:
    last = words.split()[-1] if words.split() else ""
    return last.endswith("s") or last in ("people", "men", "women", "children")


def _elliptical(previous: Question, words: str, text: str) -> Question:
    """ "And the van?": the previous question about new objects. A one-object question takes
    the new object; a two-object one replaces the first (the one the previous question was
    about) and keeps the second."""
    new = object_ref(words)
    objects = previous.objects
    replaced = (new,) if len(objects) < 2 else (new, *objects[1:])
    return replace(previous, objects=replaced, text=text, elliptical=True)
