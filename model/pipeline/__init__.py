"""Serving: from an image, a camera and a prompt to 3D boxes. `processor.py` turns them into
network input with no weights in it (as transformers' `processing_*.py` beside `modeling_*.py`),
`grounder.py` runs the network and applies the prompt's geometry (`Grounder`), `detector.py` is
the 2D detector for captions and points, `region_reader.py` the region reader's inference,
`visual_prompt.py` draws box and point prompts. Imports network, geometry and loaders; never
training or data code (import-linter contracts in pyproject.toml).
"""
