"""Training and evaluation, beside the model and outside the serving path.

`train.py` (`llmi3d train`: the trainer and its loader) with `settings.py`, `state.py`
(resumable optimizer / RNG / EMA state), `metrics.py` and `run_setup.py` (the grounder and samples
a run starts from); `targets.py` (a sample's training targets); `region.py` (the region reader's
data, augmentation and training loop); `evaluate.py` (`llmi3d eval`); `distributed.py` (DDP /
FSDP under torchrun); `scaling.py` (the paper-scale model's parameters and memory,
docs/SCALING.md). May import every other room of `model`; nothing in pipeline or service imports
it.
"""
