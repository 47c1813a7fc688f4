"""The LLMI3D network (DESIGN section 2): config and registry, tokenizer, the spatial-enhanced
image encoder (ConvNeXt HR branch, depth branch, ViT, SECBA), the causal LLM with LoRA, the 3D
Query heads and their box decoding, the Text3D baseline, and the pretrained EfficientNet the
region reader builds on. `inputs.py` holds what the network reads (`PreparedInput`), which the
pipeline's processor makes. Imports only `model.geometry` of the rest of `model`.
"""
