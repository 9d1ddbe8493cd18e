"""One switch for a secured mission (docs/security.md#one-switch-the-security-profile).

Security comes in pieces: mutual TLS, the router's access control, bundle signing on the
Explorer, signature checks (`--explorer-key`) on the Inspector and the relay. Each piece alone
leaves a hole the others were meant to close (TLS without access control admits every holder of
a mission certificate; an Inspector over TLS without `--explorer-key` checks no signature), so
a process is started under a *profile*, checked here before it opens a session:

- `secure` (`--secure`, or `security.profile: secure`): every piece its role has, together;
  anything missing is refused at start with one line naming it.
- `lab` (`--insecure`, or `security.profile: lab`): runs with whatever is configured, after a
  WARNING banner naming every piece that is off. For development on one machine only.
- neither (`security.profile: null`, the default): a mutual TLS link is taken as the intent to
  secure the mission, so it is `secure` and a partial setup is refused; a clear link (no TLS
  files) runs as `lab`, with its banner. A partial setup never runs quietly.

Pure: `Pieces` in, `Verdict` out (or `SecurityProfileError`); no I/O. The CLIs build the
pieces from their config and options (`explorer_pieces`, `inspector_pieces`, `relay_pieces`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

Profile = Literal["secure", "lab"]
Role = Literal["explorer", "inspector", "relay"]

# What each piece is called in the one-line refusal and in the banner, per role: the setting or
# option that turns it on, so the line says what to do.
_NAMES: dict[Role, dict[str, str]] = {
    "explorer": {
        "tls": "mutual TLS (nodes.tls_root_ca, nodes.tls_certificate, nodes.tls_private_key)",
        "access_control": "access control (nodes.access_control: true)",
        "signing": "bundle signing (nodes.signing_key)",
    },
    "inspector": {
        "tls": "mutual TLS (--tls-ca, --tls-cert, --tls-key)",
        "signing": "signature checks (--explorer-key)",
    },
    "relay": {
        "tls": "mutual TLS (--tls-ca, --tls-cert, --tls-key)",
        "access_control": "access control on its router (nodes.access_control: true)",
        "signing": "signature checks (--explorer-key)",
    },
}


class SecurityProfileError(ValueError):
    """A process whose security is partial (or not the `secure` profile asked for): refused at
    start. The CLIs print it as one line, exit code 2 (explorer/cli_errors.py)."""

    hint = "configure what is missing, or pass --insecure to run it as a lab setup (docs/security.md)"


@dataclass(frozen=True)
class Pieces:
    """What one process has configured. `access_control` is None for a role without a router
    of its own (the Inspector); `signing` is the Explorer's signing key, or the Inspector's and
    relay's `--explorer-key`."""

    role: Role
    tls: bool
    signing: bool
    access_control: bool | None = None

    def off(self) -> list[str]:
        """The names of the pieces that are off, in the order of `_NAMES[role]`."""
        names = _NAMES[self.role]
        state = {"tls": self.tls, "access_control": self.access_control, "signing": self.signing}
        return [name for piece, name in names.items() if not state[piece]]


@dataclass(frozen=True)
class Verdict:
    """The profile a process runs under and what is off in it (empty under `secure`)."""

    profile: Profile
    off: tuple[str, ...]
    chosen: bool  # the profile was asked for (flag or config), not inferred from the TLS files

    def banner(self, prog: str) -> str | None:
        """The one-line WARNING a lab run prints at start (None under `secure`)."""
        if self.profile == "secure":
            return None
        why = "--insecure / security.profile: lab" if self.chosen else "no TLS files: a lab setup"
        off = ", ".join(self.off) if self.off else "nothing (but the secure profile is not enforced)"
        return f"{prog}: WARNING: NOT SECURED ({why}); off: {off}. Use --secure between robots (docs/security.md)"


def check(pieces: Pieces, profile: Profile | None) -> Verdict:
    """The profile `pieces` runs under, given the one asked for (None: inferred, see the module
    docstring). Raises SecurityProfileError, one line naming every missing piece, where the
    profile is (or is inferred as) `secure` and a piece is off."""
    off = tuple(pieces.off())
    if profile == "lab":
        return Verdict("lab", off, chosen=True)
    if profile is None and not pieces.tls:
        return Verdict("lab", off, chosen=False)
    if off:
        why = "--secure / security.profile: secure" if profile == "secure" else "mutual TLS is on"
        raise SecurityProfileError(
            f"the secure profile ({why}) needs every piece of the {pieces.role}'s security; missing: {', '.join(off)}"
        )
    return Verdict("secure", (), chosen=profile is not None)


def explorer_pieces(nodes) -> Pieces:
    """The pieces of an Explorer process (`explorer serve`, `explorer node ...`) from its
    `config.NodesConfig`: every node of one mission shares its nodes section, so each is held to
    the whole Explorer's profile."""
    return Pieces("explorer", nodes.tls_root_ca is not None, nodes.signing_key is not None, nodes.access_control)


def inspector_pieces(tls: bool, explorer_keys: int) -> Pieces:
    """The pieces of `inspector listen`: its TLS options, and how many `--explorer-key` it has."""
    return Pieces("inspector", tls, explorer_keys > 0)


def relay_pieces(nodes, explorer_key: bool = True) -> Pieces:
    """The pieces of `explorer relay` from its nodes section (its router's TLS files and access
    control); its `--explorer-key` is required by the command line anyway."""
    return Pieces("relay", nodes.tls_root_ca is not None, explorer_key, nodes.access_control)
