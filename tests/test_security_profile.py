"""The security profile (explorer/security_profile.py, docs/security.md): every partial setup of
every role refused with one line naming what is missing, the full profile accepted, a lab run
announced by a banner naming what is off; and the console scripts refusing before any session."""

from __future__ import annotations

import itertools
import subprocess
import sys
from pathlib import Path

import pytest

from explorer.config import load_config
from explorer.security_profile import (
    Pieces,
    SecurityProfileError,
    check,
    explorer_pieces,
    inspector_pieces,
    relay_pieces,
)

BIN = Path(sys.executable).parent

# Every combination of every role's pieces: (role, tls, signing, access_control).
EXPLORER = [Pieces("explorer", t, s, a) for t, s, a in itertools.product((False, True), repeat=3)]
INSPECTOR = [Pieces("inspector", t, s) for t, s in itertools.product((False, True), repeat=2)]
RELAY = [Pieces("relay", t, True, a) for t, a in itertools.product((False, True), repeat=2)]
ALL = EXPLORER + INSPECTOR + RELAY


def _full(p: Pieces) -> bool:
    return p.tls and p.signing and p.access_control is not False


def _missing_words(p: Pieces) -> list[str]:
    words = {"tls": "mutual TLS", "signing": "--explorer-key" if p.role != "explorer" else "nodes.signing_key"}
    words["access_control"] = "nodes.access_control"
    state = {"tls": p.tls, "signing": p.signing, "access_control": p.access_control}
    return [words[k] for k, on in state.items() if on is False]


@pytest.mark.parametrize("pieces", [p for p in ALL if not _full(p)], ids=repr)
def test_secure_refuses_every_partial_setup_with_one_line_naming_what_is_missing(pieces):
    with pytest.raises(SecurityProfileError) as refused:
        check(pieces, "secure")
    line = str(refused.value)
    assert "\n" not in line and "--secure" in line
    for word in _missing_words(pieces):
        assert word in line, (word, line)
    present = [
        w for w in ("mutual TLS", "nodes.access_control", "nodes.signing_key") if w not in _missing_words(pieces)
    ]
    assert not [w for w in present if w in line and pieces.role == "explorer"], line  # names only what is missing


@pytest.mark.parametrize("pieces", [p for p in ALL if p.tls and not _full(p)], ids=repr)
def test_without_a_flag_tls_means_secure_so_a_partial_tls_setup_is_refused(pieces):
    with pytest.raises(SecurityProfileError, match="mutual TLS is on"):
        check(pieces, None)


@pytest.mark.parametrize("pieces", [p for p in ALL if _full(p)], ids=repr)
@pytest.mark.parametrize("profile", ["secure", None])
def test_the_full_profile_is_accepted_without_a_banner(pieces, profile):
    verdict = check(pieces, profile)
    assert verdict.profile == "secure" and verdict.off == () and verdict.banner("explorer serve") is None


@pytest.mark.parametrize("pieces", ALL, ids=repr)
def test_lab_runs_anything_and_its_banner_names_what_is_off(pieces):
    verdict = check(pieces, "lab")
    banner = verdict.banner("explorer serve")
    assert verdict.profile == "lab" and banner is not None and "\n" not in banner
    assert banner.startswith("explorer serve: WARNING: NOT SECURED (--insecure")
    assert list(verdict.off) == pieces.off()
    for word in _missing_words(pieces):
        assert word in banner, (word, banner)


@pytest.mark.parametrize("pieces", [p for p in ALL if not p.tls], ids=repr)
def test_without_a_flag_a_clear_link_is_a_lab_run_with_its_banner(pieces):
    verdict = check(pieces, None)
    assert verdict.profile == "lab" and not verdict.chosen
    assert "no TLS files" in verdict.banner("inspector listen") and "mutual TLS" in verdict.banner("x")


def test_the_pieces_come_from_the_config_and_the_options(tmp_path):
    tls = [f"nodes.{f}={tmp_path / f}" for f in ("tls_root_ca", "tls_certificate", "tls_private_key")]
    plain = load_config()
    assert explorer_pieces(plain.nodes) == Pieces("explorer", False, False, False)
    assert plain.security.profile is None
    full = load_config(
        None,
        [
            "nodes.endpoint=tls/127.0.0.1:7447",
            *tls,
            "nodes.access_control=true",
            f"nodes.signing_key={tmp_path / 'k'}",
            "security.profile=secure",
        ],
    )
    assert explorer_pieces(full.nodes) == Pieces("explorer", True, True, True) and full.security.profile == "secure"
    assert relay_pieces(full.nodes) == Pieces("relay", True, True, True)
    assert inspector_pieces(True, 0) == Pieces("inspector", True, False)
    with pytest.raises(ValueError, match="security.profile"):
        load_config(None, ["security.profile=maybe"])


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("tls")
    subprocess.run(
        [
            str(Path(__file__).parents[1] / "deploy" / "tls" / "make-certs"),
            str(folder),
            "--inspector",
            "inspector-1",
            "--relay",
            "relay-1",
        ],
        check=True,
        capture_output=True,
        timeout=60,
    )
    return folder


def _run(prog: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / prog), *args], capture_output=True, text=True, timeout=90)


def _explorer_tls(c: Path) -> list[str]:
    return [
        "--endpoint",
        "tls/127.0.0.1:1",
        *("--set", f"nodes.tls_root_ca={c / 'ca.crt'}"),
        *("--set", f"nodes.tls_certificate={c / 'explorer-1.crt'}"),
        *("--set", f"nodes.tls_private_key={c / 'explorer-1.key'}"),
    ]


def _inspector_tls(c: Path) -> list[str]:
    return [
        "--tls-ca",
        str(c / "ca.crt"),
        "--tls-cert",
        str(c / "inspector-1.crt"),
        "--tls-key",
        str(c / "inspector-1.key"),
    ]


# (program, arguments given the cert folder and a scratch folder, words of the one line)
REFUSED = [
    # TLS on, access control and signing off: no flag is enough to refuse it.
    ("explorer", lambda c, t: ["node", "map", "--state", str(t), *_explorer_tls(c)], ["access_control", "signing_key"]),
    # TLS and access control, no signing key.
    (
        "explorer",
        lambda c, t: ["node", "handover", "--state", str(t), *_explorer_tls(c), "--set", "nodes.access_control=true"],
        ["nodes.signing_key"],
    ),
    # --secure on a clear link: everything missing.
    ("explorer", lambda c, t: ["node", "map", "--state", str(t), "--secure"], ["mutual TLS", "nodes.signing_key"]),
    # serve, TLS only: refused before it starts any node.
    ("explorer", lambda c, t: ["serve", "--input", str(c), "--state", str(t), *_explorer_tls(c)], ["access_control"]),
    # A relay over TLS whose router has no access control.
    (
        "explorer",
        lambda c, t: (
            ["relay", "--upstream", "tls/127.0.0.1:1", "--listen", "tls/127.0.0.1:2", "--store", str(t)]
            + ["--explorer-key", str(c / "bundle-signing.pub"), "--tls-ca", str(c / "ca.crt")]
            + ["--tls-cert", str(c / "relay-1.crt"), "--tls-key", str(c / "relay-1.key")]
        ),
        ["access control on its router"],
    ),
    # An Inspector over TLS without --explorer-key.
    (
        "inspector",
        lambda c, t: ["listen", "--connect", "tls/127.0.0.1:1", "--mission", "m", "--out", str(t), *_inspector_tls(c)],
        ["--explorer-key"],
    ),
    # An Inspector asked for --secure over a clear link, with the key.
    (
        "inspector",
        lambda c, t: (
            ["listen", "--connect", "tcp/127.0.0.1:1", "--mission", "m", "--out", str(t), "--secure"]
            + ["--explorer-key", str(c / "bundle-signing.pub")]
        ),
        ["mutual TLS"],
    ),
]


@pytest.mark.parametrize(("prog", "args", "words"), REFUSED)
def test_the_console_scripts_refuse_a_partial_setup_before_any_session(certs, tmp_path, prog, args, words):
    done = _run(prog, *args(certs, tmp_path / "out"))
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2, done.stderr
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: the secure profile"), done.stderr
    for word in words:
        assert word in lines[0], (word, lines[0])
    assert not (tmp_path / "out").exists()  # refused before any state was written


def test_insecure_runs_a_partial_setup_after_its_banner(certs, tmp_path):
    """The same partial Inspector, opted out with --insecure: it starts (and is stopped by its
    --exit-after-version never coming: we only read its first lines) after the banner."""
    args = ["listen", "--connect", "tls/127.0.0.1:1", "--mission", "m", "--out", str(tmp_path / "out")]
    proc = subprocess.Popen(
        [str(BIN / "inspector"), *args, *_inspector_tls(certs), "--insecure"],
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
    )
    try:
        first = proc.stderr.readline()
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    assert first.startswith("inspector listen: WARNING: NOT SECURED (--insecure"), first
    assert "signature checks (--explorer-key)" in first and "mutual TLS" not in first
