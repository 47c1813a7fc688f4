"""The serving path loads no training or data code (issue 22): what a preprocessing pool process
and the grounder import, checked in a fresh interpreter (import-linter checks the same statically,
lazy imports included: pyproject.toml)."""

from __future__ import annotations

import json
import subprocess
import sys

SERVING = (
    "model.pipeline.grounder",
    "model.pipeline.processor",
    "model.loaders.tokenizers",
    "service.preprocess",
    "service.grounding",
)


def test_the_serving_path_imports_no_training_or_data_module() -> None:
    code = (
        "import json, sys\n"
        + "".join(f"import {m}\n" for m in SERVING)
        + "print(json.dumps(sorted(m for m in sys.modules if m.startswith('model'))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    loaded = json.loads(out.stdout)
    assert "model.pipeline.grounder" in loaded and "model.geometry.box_fit" in loaded
    assert [m for m in loaded if m.startswith(("model.training", "model.data"))] == []
