"""The main job's recording cache: the embedded default mine, simulated once and kept in
`runs/cache/` under a digest of the simulator's config and code."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from explorer.sim.config import SimConfig


def default_sim_config(seed: int = 0, duration_s: float = 40.0) -> SimConfig:
    return SimConfig(world="procedural", seed=seed, duration_s=duration_s)


def simulator_digest() -> str:
    """Digest of the simulator's own source (explorer/sim/*.py): its ground truth changes with
    the code, not only with the config, and a cached mine must not outlive the code it came from."""
    h = hashlib.sha256()
    for path in sorted((Path(__file__).parents[1] / "sim").glob("*.py")):
        h.update(path.name.encode() + b"\0" + path.read_bytes())
    return h.hexdigest()


def recording_key(sim: SimConfig) -> str:
    """Cache folder name: readable part + digest of every simulator field, the ground-truth
    format version and the simulator's code, so neither a changed config nor a changed
    simulator reuses a stale mine."""
    from explorer.sim.run import GT_VERSION

    blob = json.dumps(
        {"sim": sim.model_dump(mode="json"), "gt": GT_VERSION, "code": simulator_digest()}, sort_keys=True
    )
    digest = hashlib.sha256(blob.encode()).hexdigest()[:8]
    world = Path(str(sim.world)).stem if sim.world not in ("procedural", "gm-kum") else sim.world
    return f"{world}-seed{sim.seed}-{sim.duration_s:g}s-{digest}"


def ensure_recording(sim: SimConfig, cache_dir: Path, progress: bool = True) -> tuple[Path, bool]:
    """The simulated recording for `sim`, from the cache or simulated now (into a temporary
    folder renamed at the end, so an interrupted simulation never leaves a half mine).
    Returns (folder with bag/ and ground_truth.json, whether it came from the cache)."""
    import shutil

    from explorer.sim.run import simulate

    target = Path(cache_dir) / recording_key(sim)
    if (target / "ground_truth.json").exists() and (target / "bag" / "metadata.yaml").exists():
        return target, True
    partial = target.with_name(target.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.parent.mkdir(parents=True, exist_ok=True)
    simulate(sim, partial, progress=progress)
    shutil.rmtree(target, ignore_errors=True)
    partial.rename(target)
    return target, False
