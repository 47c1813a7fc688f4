"""VQA on real photographs through /v1/chat/completions, beside constant baselines (issue 25).

Every question of real_dev's vqa.json is sent to the server (the app in this process, driven
through httpx's ASGI transport, one client) in the OpenAI chat-completions shape: the image as a
data URL, the question as text, the frame's intrinsics in the `llmi3d` extension. The answer's
first number with its unit (metres; "cm" and "ft" converted) or its first yes / no is read and
scored per kind:

    distance   within 15 % of the true distance of the box centre
    height     within 20 % of the true height
    closer     the right yes / no ("is A closer to the camera than B?")
    left       the right yes / no ("is A to the left of B?")

Constant baselines that learn nothing, on the same questions: the set's median distance and
median height, and the more frequent answer of each yes/no kind. `answered` is the share of
answers that carry a number with a unit (distance, height) or a yes / no.

`--wording own` asks the same questions in other words (`OWN_TEMPLATES`, four of ours per kind,
not vqa.json's: "How far is it to ...", "How tall would you say ... is?", "Does ... stand closer
to the camera than ...?", "From my viewpoint, is ... left of ...?"), about the same objects said
otherwise (bench/real_photos.py `own_caption`: "the car closest to the camera", "the 2nd person
from right"), the check that the answers do not hang on vqa.json's wordings.

`--intents` scores intents.json (a need, not an object) as grounding: the answer's first
detection against the object the need calls for, its 3D IoU (Acc@0.25) and whether it is the
right object (2D IoU of its box with the object's dataset box at least 0.5), beside the box
prompt (the object's dataset 2D box, its category as the caption) on the same objects.

Latency: each VQA turn on a KITTI frame, and a /ground caption request ("the car") on the same
frame in the same run; the p50s and their ratio.

    python bench/vqa_real.py [--wording own] [--intents] [--limit N]

Writes bench/results/vqa_real[-own].json.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import os
import re
import statistics
import sys
import time
import zlib
from pathlib import Path
from typing import Any

import torch

try:
    from bench.real_photos import intents_summary, own_caption
except ImportError:  # run as a script: bench/ is on sys.path
    from real_photos import intents_summary, own_caption  # type: ignore[no-redef]

RESULTS = Path(__file__).resolve().parent / "results"
SHARED = Path(
    os.environ.get("LLMI3D_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")
)
REAL_DEV = SHARED / "real_dev"
TOLERANCE = {"distance": 0.15, "height": 0.20}
_NUMBER = re.compile(r"(-?\d+(?:\.\d+)?)\s*(m|metres|meters|cm|centimetres|ft|feet)\b", re.I)
_YES_NO = re.compile(r"\b(yes|no)\b", re.I)
_UNIT = {"m": 1.0, "metres": 1.0, "meters": 1.0, "cm": 0.01, "centimetres": 0.01}
_UNIT |= {"ft": 0.3048, "feet": 0.3048}


def first_metres(text: str) -> float | None:
    """The first number with a length unit in `text`, in metres; None without one."""
    found = _NUMBER.search(text)
    if found is None:
        return None
    return float(found.group(1)) * _UNIT[found.group(2).lower()]


def first_yes_no(text: str) -> str | None:
    found = _YES_NO.search(text)
    return None if found is None else found.group(1).lower()


# `--wording own`: each kind asked in templates of ours, one per question by a stable hash.
OWN_TEMPLATES: dict[str, tuple[str, ...]] = {
    "distance": (
        "What is the distance to {a}?",
        "How far is it to {a}?",
        "How many meters away is {a}?",
        "Roughly how far from the camera is {a}?",
    ),
    "height": (
        "What's the height of {a}, roughly?",
        "How tall would you say {a} is?",
        "What height is {a}?",
        "Could you estimate the height of {a}?",
    ),
    "closer": (
        "Is {a} nearer to us than {b}?",
        "Does {a} stand closer to the camera than {b}?",
        "Is {a} at a smaller distance than {b}?",
        "Is {a} closer than {b} is?",
    ),
    "left": (
        "Is {a} on the left of {b}?",
        "From my viewpoint, is {a} left of {b}?",
        "Is {a} on the left-hand side of {b}?",
        "Is {a} further to the left than {b}?",
    ),
}


def own_wording(question: dict[str, Any]) -> str:
    """The question in words of ours: its objects said otherwise (bench/real_photos.py
    `own_caption`) in one of the kind's `OWN_TEMPLATES`."""
    from model.language.questions import parse_question

    image = question["image"]
    refs = [own_caption(o.caption, image) for o in parse_question(question["canonical"]).objects]
    templates = OWN_TEMPLATES[question["kind"]]
    pick = zlib.crc32(f"{image}/{question['canonical']}".encode())
    return templates[pick % len(templates)].format(a=refs[0], b=refs[-1])


def score(kind: str, answer: str, truth: Any) -> tuple[bool, bool]:
    """(answered: the answer carries its number with a unit or its yes/no, right)."""
    if kind in TOLERANCE:
        value = first_metres(answer)
        if value is None:
            return False, False
        return True, abs(value - float(truth)) <= TOLERANCE[kind] * float(truth)
    said = first_yes_no(answer)
    return said is not None, said == truth


def baselines(questions: list[dict[str, Any]]) -> dict[str, float]:
    out = {}
    for kind in ("distance", "height"):
        truths = [float(q["answer"]) for q in questions if q["kind"] == kind]
        if truths:
            median = statistics.median(truths)
            right = [abs(median - t) <= TOLERANCE[kind] * t for t in truths]
            out[kind] = sum(right) / len(right)
    for kind in ("closer", "left"):
        truths = [q["answer"] for q in questions if q["kind"] == kind]
        if truths:
            out[kind] = max(truths.count("yes"), truths.count("no")) / len(truths)
    return out


def iou_2d(a: list[float], b: list[float]) -> float:
    from model.geometry.box_fit import box_iou_2d

    t = torch.tensor
    return float(box_iou_2d(t(a, dtype=torch.float64), t(b, dtype=torch.float64)))


def data_url(path: Path) -> str:
    media = "image/png" if path.suffix == ".png" else "image/jpeg"
    return f"data:{media};base64,{base64.b64encode(path.read_bytes()).decode()}"


def camera_of(image: dict[str, Any]) -> dict[str, float]:
    K = image["K"]
    return {"fx": K[0][0], "fy": K[1][1], "cx": K[0][2], "cy": K[1][2]}


async def run(args: argparse.Namespace) -> dict[str, Any]:
    import httpx

    from service.main import create_app
    from service.settings import Settings

    root = Path(args.data)
    images = {
        im["file"]: im for im in json.loads((root / "annotations.json").read_text())["images"]
    }
    questions = json.loads((root / "vqa.json").read_text())["questions"][: args.limit]
    urls = {name: data_url(root / name) for name in images}
    settings = Settings(model=args.model, preprocess_processes=0, threads=1, detector_threads=1)
    app = create_app(settings)
    rows, vqa_ms, ground_ms = [], [], []
    async with app.router.lifespan_context(app):
        while app.state.status == "loading":
            await asyncio.sleep(0.05)
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://b", timeout=120) as c:
            for q in questions:
                image = images[q["image"]]
                text = own_wording(q) if args.wording == "own" else q["canonical"]
                body = {
                    "model": "llmi3d",
                    "messages": [
                        {
                            "role": "user",
                            "content": [
                                {"type": "image_url", "image_url": {"url": urls[q["image"]]}},
                                {"type": "text", "text": text},
                            ],
                        }
                    ],
                    "llmi3d": {"camera": camera_of(image)},
                }
                started = time.perf_counter()
                r = await c.post("/v1/chat/completions", json=body)
                elapsed = 1000 * (time.perf_counter() - started)
                r.raise_for_status()
                ext = r.json()["llmi3d"]
                answer = ext["answer"] or ""
                answered, right = score(q["kind"], answer, q["answer"])
                used = [d["bbox_2d"] for d in ext["detections"]]
                truth = [image["objects"][i]["bbox_2d"] for i in q["refs"]]
                rows.append(
                    {
                        **q,
                        "asked": text,
                        "reply": answer,
                        "answered": answered,
                        "right": right,
                        # the answer used the objects asked about (2D IoU >= 0.5, in order)
                        "right_objects": len(used) == len(truth)
                        and all(iou_2d(u, t) >= 0.5 for u, t in zip(used, truth, strict=True)),
                    }
                )
                if q["image"].startswith("kitti"):
                    vqa_ms.append(elapsed)
                    ground = {
                        "image": urls[q["image"]],
                        "camera": camera_of(image),
                        "prompt": {"text": "the car"},
                    }
                    started = time.perf_counter()
                    (await c.post("/ground", json=ground)).raise_for_status()
                    ground_ms.append(1000 * (time.perf_counter() - started))
            intents = await score_intents(c, root, images, urls) if args.intents else None
    kinds = sorted({q["kind"] for q in questions})
    base = baselines(questions)
    per_kind = {}
    for kind in kinds:
        mine = [r for r in rows if r["kind"] == kind]
        per_kind[kind] = {
            "accuracy": sum(r["right"] for r in mine) / len(mine),
            "answered": sum(r["answered"] for r in mine) / len(mine),
            "right_objects": sum(r["right_objects"] for r in mine) / len(mine),
            "accuracy_when_right_objects": sum(r["right"] for r in mine if r["right_objects"])
            / max(1, sum(r["right_objects"] for r in mine)),
            "constant_baseline": base.get(kind),
            "n": len(mine),
        }
    p50_vqa, p50_ground = statistics.median(vqa_ms), statistics.median(ground_ms)
    return {
        "model": args.model,
        "wording": args.wording,
        "n": len(rows),
        "per_kind": per_kind,
        "answered": sum(r["answered"] for r in rows) / len(rows),
        "latency_ms": {
            "vqa_p50_kitti": p50_vqa,
            "ground_caption_p50_kitti": p50_ground,
            "ratio": p50_vqa / p50_ground,
            "n": len(vqa_ms),
            "clients": 1,
        },
        "intents": intents,
        "rows": rows,
    }


async def score_intents(
    client: Any, root: Path, images: dict[str, Any], urls: dict[str, str]
) -> dict[str, Any]:
    """intents.json as grounding (module docstring), with the box prompt on the same objects."""
    from model.geometry import box_corners
    from model.geometry.box_fit import box_iou_2d
    from model.geometry.iou3d import box3d_iou

    def corners(center: Any, size: dict[str, float] | tuple, rotation: Any) -> torch.Tensor:
        lhw = (size["length"], size["height"], size["width"]) if isinstance(size, dict) else size
        t = torch.tensor
        return box_corners(
            t(center, dtype=torch.float64),
            t(lhw, dtype=torch.float64),
            t(rotation, dtype=torch.float64),
        )

    def judge(det: dict[str, Any] | None, obj: dict[str, Any]) -> tuple[float, bool]:
        if det is None:
            return 0.0, False
        b = det["box_3d"]
        size = (b["size"]["length"], b["size"]["height"], b["size"]["width"])
        iou = float(
            box3d_iou(
                corners(b["center"], size, b["rotation"]["matrix"])[None],
                corners(obj["center"], obj["size"], obj["rotation"])[None],
            )[0]
        )
        overlap = float(
            box_iou_2d(
                torch.tensor(det["bbox_2d"], dtype=torch.float64),
                torch.tensor(obj["bbox_2d"], dtype=torch.float64),
            )
        )
        return iou, overlap >= 0.5

    rows = []
    for q in json.loads((root / "intents.json").read_text())["questions"]:
        image = images[q["image"]]
        obj = image["objects"][q["index"]]
        base = {"image": urls[q["image"]], "camera": camera_of(image)}
        r = await client.post(
            "/ground", json={**base, "prompt": {"text": q["question"]}, "task": "vqa"}
        )
        r.raise_for_status()
        body = r.json()
        det = body["detections"][0] if body["detections"] else None
        iou, right = judge(det, obj)
        prompt = {"text": f"the {q['category']}", "box_2d": obj["bbox_2d"]}
        box = (await client.post("/ground", json={**base, "prompt": prompt})).json()
        box_iou, _ = judge(box["detections"][0], obj)
        rows.append(
            {
                **q,
                "reply": body["answer"],
                "iou3d": iou,
                "right_object": right,
                "box_prompt_iou3d": box_iou,
            }
        )
    return intents_summary(rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="default")
    parser.add_argument("--data", default=str(REAL_DEV))
    parser.add_argument("--wording", choices=("canonical", "own"), default="canonical")
    parser.add_argument("--intents", action="store_true")
    parser.add_argument("--limit", type=int, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    result = asyncio.run(run(args))
    RESULTS.mkdir(exist_ok=True)
    suffix = "" if args.wording == "canonical" else f"-{args.wording}"
    out = RESULTS / f"vqa_real{suffix}.json"
    out.write_text(json.dumps(result, indent=1))
    for kind, row in result["per_kind"].items():
        print(
            f"{kind:9s} acc {row['accuracy']:.3f}  constant {row['constant_baseline']:.3f}  "
            f"answered {row['answered']:.3f}  right objects {row['right_objects']:.3f} "
            f"(acc there {row['accuracy_when_right_objects']:.3f})  n {row['n']}"
        )
    lat = result["latency_ms"]
    print(
        f"p50 VQA {lat['vqa_p50_kitti']:.0f} ms, /ground caption "
        f"{lat['ground_caption_p50_kitti']:.0f} ms, ratio {lat['ratio']:.2f}"
    )
    if result["intents"]:
        i = result["intents"]
        print(
            f"intents: right object {i['right_object']}/{i['n']}, Acc@0.25 {i['acc25']:.2f} "
            f"(box prompt {i['box_prompt_acc25']:.2f})"
        )
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
