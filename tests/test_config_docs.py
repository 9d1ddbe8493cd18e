"""docs/config.md is generated from the pydantic configs (`python -m explorer.config_docs`): fail
when someone changed a config without regenerating it, like schema/generate.py --check."""

from __future__ import annotations

from explorer.config import MissionConfig
from explorer.config_docs import DOC, render


def test_config_reference_is_up_to_date():
    assert DOC.exists(), "docs/config.md missing: run `python -m explorer.config_docs`"
    assert DOC.read_text() == render(), "docs/config.md is stale: run `python -m explorer.config_docs`"


def test_reference_names_every_field():
    text = render()
    for section, model in MissionConfig.model_fields.items():
        sub = model.annotation
        fields = getattr(sub, "model_fields", None)
        if fields is None:
            assert f"`{section}`" in text
            continue
        assert f"### `{section}` ({sub.__name__})" in text
        for name in fields:
            assert f"| `{name}` |" in text, f"{section}.{name}"
