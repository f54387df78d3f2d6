"""Text encoders, used by both backends: `sentence.py` (the default model's MiniLM on onnxruntime,
no torch) and `encoders.py` (torch callers: SD's CLIP text encoder, and the sentence encoder with
torch tensors out; `open_text_encoder` picks by the folder's config)."""
