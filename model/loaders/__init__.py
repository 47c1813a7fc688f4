"""Weight loaders: standard checkpoints (Hugging Face, timm, OpenCLIP) into our own modules.

All weight-name mapping lives here (vLLM style: the modules know nothing of other formats):

- `weights.py`: safetensors files and sharded folders (`WeightSource`), `LoaderError`.
- `llama.py`: a LLaMA-family LLM → `model.network.decoder.Decoder`.
- `clip.py`: a CLIP vision tower → `model.network.clip_vit.CLIPVisionTower` (the LR branch).
- `convnext.py`: ConvNeXt in HF `ConvNextModel`, timm, OpenCLIP or original naming → the HR branch.
- `llava.py`: a LLaVA-1.5 folder (CLIP + projector + LLaMA + tokenizer) → `LLMI3D`.
"""
