"""Tools that make the Explorer's artefacts, outside the runtime package (like
segment-anything's scripts/export_onnx_model.py): `clipseg_export` turns CLIPSeg into the ONNX
bundle `explorer.see` runs. They need the `[export]` extra (torch, transformers, onnx); the
runtime (explorer, inspector_stub, schema) never imports them, and `explorer model export`
imports them only when run."""
