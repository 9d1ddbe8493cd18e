"""A Node.js consumer (tests/node/consumer.mjs, stock msgpack + ajv) decodes every golden vector
and validates it against the JSON Schemas: proof that the wire format is usable without our Python."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

NODE_DIR = Path(__file__).parent / "node"
SCHEMA_DIR = Path(__file__).parents[1] / "schema"


def _node() -> str:
    node = shutil.which("node")
    ready = node and (NODE_DIR / "node_modules" / "ajv").is_dir() and (NODE_DIR / "node_modules" / "@msgpack").is_dir()
    if not ready:
        message = "node or tests/node/node_modules missing: run `make setup` (npm ci in tests/node)"
        if os.environ.get("CI"):
            pytest.fail(message)  # CI must prove the cross-language contract, never skip it
        pytest.skip(message)
    return node


def _consume(schema_dir: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [_node(), "consumer.mjs", str(schema_dir)], cwd=NODE_DIR, capture_output=True, text=True, timeout=120
    )


def test_node_decodes_and_validates_every_vector():
    result = _consume(SCHEMA_DIR)
    assert result.returncode == 0, result.stdout + result.stderr
    n_vectors = len(list((SCHEMA_DIR / "vectors").glob("*.msgpack")))
    assert f"{n_vectors} passed, 0 failed" in result.stdout


def test_node_consumer_catches_a_wrong_documented_value(tmp_path):
    """The consumer really compares values and validates schemas: a doctored copy must fail."""
    shutil.copytree(SCHEMA_DIR / "json", tmp_path / "json")
    shutil.copytree(SCHEMA_DIR / "vectors", tmp_path / "vectors")
    doc_path = tmp_path / "vectors" / "odometry.json"
    doc = json.loads(doc_path.read_text())
    doc["payload"]["position"][1] = -3.0
    doc_path.write_text(json.dumps(doc))
    schema_path = tmp_path / "json" / "ack.json"
    schema = json.loads(schema_path.read_text())
    schema["properties"]["complete"] = {"type": "string"}
    schema_path.write_text(json.dumps(schema))
    result = _consume(tmp_path)
    assert result.returncode == 1
    assert "FAIL odometry: payload.position[1]" in result.stdout
    assert "FAIL ack:" in result.stdout
