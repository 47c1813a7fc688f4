"""The MiniLM similarity an unknown noun needs to be taken as a known category (issue 23).

`model/language/vocabulary.py` maps a noun that no table names to the nearest known noun by
all-MiniLM-L6-v2 and accepts it at `ENCODER_THRESHOLD`. This bench chooses that threshold on
words that are in neither the vocabulary's tables nor real_dev's captions: object names a person
might use for a known category (`SAME`: "limousine" → car) and words that name no category
(`NONE`: scenery, parts of things, abstract words). A word is right when the encoder's category
is one of its accepted ones at or above the threshold, or when a `NONE` word stays below it.
The threshold reported is the middle of the widest best-accuracy range. Compounds whose last
words the tables know ("wine bottle") are mapped by their head noun, not by the encoder, and
are listed apart.

    python bench/vocabulary_threshold.py     # writes bench/results/vocabulary_threshold.json
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from model.language.vocabulary import (
    ENCODER_THRESHOLD,
    NOUNS,
    category_of,
    lookup,
    nearest_noun,
)

RESULTS = Path(__file__).resolve().parent / "results"

# word → the categories it may be taken as (more than one where people disagree).
SAME: dict[str, tuple[str, ...]] = {
    "limousine": ("car",),
    "roadster": ("car",),
    "minicab": ("car",),
    "police car": ("car",),
    "toddler": ("pedestrian",),
    "schoolboy": ("pedestrian",),
    "schoolgirl": ("pedestrian",),
    "pensioner": ("pedestrian",),
    "policewoman": ("pedestrian",),
    "baby": ("pedestrian",),
    "grandma": ("pedestrian",),
    "nurse": ("pedestrian",),
    "recliner": ("chair", "sofa"),
    "bar stool": ("chair",),
    "desk chair": ("chair",),
    "loveseat": ("sofa",),
    "mattress": ("bed",),
    "bunk bed": ("bed",),
    "double bed": ("bed",),
    "street lamp": ("lamp",),
    "chandelier": ("lamp",),
    "lantern": ("lamp",),
    "wall lamp": ("lamp",),
    "armoire": ("cabinet", "dresser"),
    "sideboard": ("cabinet", "dresser"),
    "filing cabinet": ("cabinet",),
    "puppy dog": ("dog",),
    "poodle": ("dog",),
    "spaniel": ("dog",),
    "tomcat": ("cat",),
    "stallion": ("horse",),
    "pigeon": ("bird",),
    "seagull": ("bird",),
    "ferry": ("boat",),
    "speedboat": ("boat",),
    "jetliner": ("airplane",),
    "garbage truck": ("truck",),
    "fire engine": ("truck",),
    "tow truck": ("truck",),
    "campervan": ("van",),
    "trolleybus": ("bus", "tram"),
    "dirt bike": ("motorcycle", "bicycle"),
    "mountain bike": ("bicycle",),
    "e-bike": ("bicycle",),
    "beer mug": ("cup",),
    "wine bottle": ("bottle",),
    "water bottle": ("bottle",),
    "flat screen": ("television", "monitor"),
    "smart tv": ("television",),
    "laptop computer": ("laptop",),
    "iphone": ("cell phone",),
    "alarm clock": ("clock",),
    "wall clock": ("clock",),
    "coffee mug": ("cup",),
    "flowerpot": ("potted plant",),
    "cactus": ("potted plant",),
    "throw pillow": ("pillow",),
    "picnic table": ("table",),
    "office table": ("table", "desk"),
    "washbasin": ("sink",),
    "freezer": ("refrigerator",),
    "stove": ("oven",),
    "skylight": ("window",),
    "portrait": ("picture",),
    "cardboard box": ("box",),
    "recycling bin": ("bin",),
    "traffic barrier": ("barrier",),
}
NONE: tuple[str, ...] = (
    "cloud", "sky", "road", "tree", "building", "shadow", "happiness", "street", "wall", "floor",
    "ceiling", "grass", "mountain", "river", "curtain", "carpet", "rug", "sidewalk", "idea",
    "music", "fence", "pole", "billboard", "windshield", "tyre", "wheel", "headlight", "engine",
    "skyscraper", "bridge", "tunnel", "crosswalk", "parking lot", "intersection", "snow", "rain",
    "sunlight", "reflection", "smoke", "weather", "view", "horizon", "hill", "forest", "beach",
    "water", "stairs", "corridor", "room", "kitchen", "garden", "roof", "chimney", "balcony",
    "garage", "house", "time", "money", "question", "distance", "speed", "thing", "stuff",
)  # fmt: skip


def main() -> int:
    torch.set_num_threads(1)
    known = [w for w in [*SAME, *NONE] if lookup(w) is not None]
    if known:
        raise SystemExit(f"not unknown words (the tables name them): {known}")
    # Compounds whose head noun the tables know never reach the encoder ("wine bottle").
    by_head = {w: category_of(w, use_encoder=False) for w in [*SAME, *NONE]}
    by_head = {w: c for w, c in by_head.items() if c is not None}
    rows = []
    for word, accepted in [*SAME.items(), *((w, ()) for w in NONE)]:
        if word in by_head:
            continue
        noun, similarity = nearest_noun(word)
        rows.append(
            {
                "word": word,
                "accepted": list(accepted),
                "nearest": noun,
                "category": NOUNS[noun],
                "similarity": round(similarity, 4),
                "right_if_taken": NOUNS[noun] in accepted,
            }
        )
    sims = np.array([r["similarity"] for r in rows])
    right = np.array([r["right_if_taken"] for r in rows])
    none = np.array([not r["accepted"] for r in rows])
    grid = np.round(np.arange(0.40, 0.96, 0.01), 2)
    sweep = []
    for t in grid:
        taken = sims >= t
        correct = np.where(taken, right, none)
        sweep.append(
            {
                "threshold": float(t),
                "accuracy": round(float(correct.mean()), 4),
                "same_taken_right": round(float((taken & right)[~none].mean()), 4),
                "same_taken_wrong": round(float((taken & ~right)[~none].mean()), 4),
                "none_taken": round(float(taken[none].mean()), 4),
            }
        )
    best = max(s["accuracy"] for s in sweep)
    tied = [s["threshold"] for s in sweep if s["accuracy"] == best]
    # The widest run of consecutive best thresholds, its middle.
    runs: list[list[float]] = [[tied[0]]]
    for t in tied[1:]:
        if round(t - runs[-1][-1], 2) <= 0.01:
            runs[-1].append(t)
        else:
            runs.append([t])
    widest = max(runs, key=len)
    chosen = round(float(np.mean([widest[0], widest[-1]])), 2)
    report = {
        "description": __doc__.split("\n\n")[0],
        "n_same": len(SAME),
        "n_none": len(NONE),
        "by_head_noun": {w: [c, c in SAME.get(w, ())] for w, c in by_head.items()},
        "n_by_encoder": len(rows),
        "best_accuracy": best,
        "best_range": [widest[0], widest[-1]],
        "chosen_threshold": chosen,
        "shipped_threshold": ENCODER_THRESHOLD,
        "at_shipped": next(s for s in sweep if abs(s["threshold"] - ENCODER_THRESHOLD) < 1e-9),
        "sweep": sweep,
        "words": rows,
    }
    RESULTS.mkdir(exist_ok=True)
    out = RESULTS / "vocabulary_threshold.json"
    out.write_text(json.dumps(report, indent=1) + "\n")
    for s in sweep[::5]:
        print(s)
    print(f"best accuracy {best} on {widest[0]}..{widest[-1]}: threshold {chosen}")
    print(f"shipped {ENCODER_THRESHOLD}: {report['at_shipped']}")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
