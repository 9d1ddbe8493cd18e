"""Reading the service units as systemd does, for the tests of deploy/systemd/ and
deploy/container/: the EnvironmentFile's variables and the ExecStart command line."""

from __future__ import annotations

import re
import shlex
from pathlib import Path


def parse_env_file(path: Path, unquote: bool = True) -> dict[str, str]:
    """systemd's EnvironmentFile: KEY=VALUE lines, # comments, a value in double quotes
    (`unquote=False`: the quotes kept, as `docker run --env-file` reads the same file)."""
    env = {}
    for line in path.read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        key, _, value = line.partition("=")
        quoted = value.startswith('"') and value.endswith('"') and len(value) >= 2
        env[key] = value[1:-1] if quoted and unquote else value
    return env


def exec_start(unit: Path, env: dict[str, str], state_root: Path) -> list[str]:
    """The unit's ExecStart as systemd runs it (systemd.service(5), "Command lines"): `%S` is the
    state root, `${VAR}` is one word, a word that is `$VAR` is the value split at whitespace
    (zero or more words)."""
    line = next(ln for ln in unit.read_text().splitlines() if ln.startswith("ExecStart="))
    argv: list[str] = []
    for word in shlex.split(line.removeprefix("ExecStart=").replace("%S", str(state_root))):
        if re.fullmatch(r"\$[A-Z_]+", word):
            argv += env.get(word[1:], "").split()
        else:
            argv.append(re.sub(r"\$\{([A-Z_]+)\}", lambda m: env[m.group(1)], word))
    return argv
