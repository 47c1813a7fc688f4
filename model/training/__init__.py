"""Training and evaluation beside the model, not inside the serving path: `train.py` (`llmi3d
train`: the trainer, resumable state, EMA, metrics), `targets.py` (the training targets of a
sample), `region.py` (the region reader's data, augmentation and training loop), `evaluate.py`
(`llmi3d eval`), `distributed.py` (DDP / FSDP under torchrun), `sizing.py` (paper-scale sizing).
May import every other room of `model`; nothing in pipeline or service imports it.
"""
