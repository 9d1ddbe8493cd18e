"""Certificates and keys (issue 20 part 6): what make-certs issues, what a process refuses to load."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID

from explorer.transport import TlsFiles
from schema import signing

MAKE_CERTS = Path(__file__).parents[1] / "deploy" / "tls" / "make-certs"
pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="make-certs needs openssl")


@pytest.fixture(scope="module")
def mission(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("certs") / "mission"
    subprocess.run([str(MAKE_CERTS), str(out), "--inspector", "inspector-1"], check=True, capture_output=True)
    return out


def _usages(path: Path) -> set:
    cert = x509.load_pem_x509_certificate(path.read_bytes())
    return set(cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value)


def test_inspectors_are_clients_only_and_the_explorer_both(mission):
    assert _usages(mission / "inspector-1.crt") == {ExtendedKeyUsageOID.CLIENT_AUTH}
    assert _usages(mission / "explorer-1.crt") == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}


def test_a_bridge_is_a_client_only(tmp_path):
    """`make-certs --bridge`: the live-input bridge only dials the Explorer's router."""
    out = tmp_path / "mission"
    subprocess.run([str(MAKE_CERTS), str(out), "--bridge", "bridge-explorer-1"], check=True, capture_output=True)
    assert _usages(out / "bridge-explorer-1.crt") == {ExtendedKeyUsageOID.CLIENT_AUTH}
    cert = x509.load_pem_x509_certificate((out / "bridge-explorer-1.crt").read_bytes())
    assert cert.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)[0].value == "bridge-explorer-1"
    assert (out / "bridge-explorer-1.key").stat().st_mode & 0o077 == 0


def test_the_ca_key_is_kept_apart(mission):
    assert not (mission / "ca.key").exists()
    assert sorted(p.name for p in mission.glob("*.key")) == ["bundle-signing.key", "explorer-1.key", "inspector-1.key"]
    ca_key = mission / "ca-private" / "ca.key"
    assert ca_key.stat().st_mode & 0o777 == 0o600 and (mission / "ca-private").stat().st_mode & 0o777 == 0o700
    # running again adds an identity with the same CA
    subprocess.run([str(MAKE_CERTS), str(mission), "--inspector", "inspector-2"], check=True, capture_output=True)
    ca = x509.load_pem_x509_certificate((mission / "ca.crt").read_bytes())
    added = x509.load_pem_x509_certificate((mission / "inspector-2.crt").read_bytes())
    assert added.issuer == ca.subject
    added.verify_directly_issued_by(ca)


def test_a_private_key_readable_by_others_is_refused(mission, tmp_path):
    key = tmp_path / "bundle-signing.key"
    shutil.copy(mission / "bundle-signing.key", key)
    key.chmod(0o600)
    signing.load_private_key(key)
    key.chmod(0o644)
    with pytest.raises(PermissionError, match="mode 644, readable beyond its owner"):
        signing.load_private_key(key)
    tls_key = tmp_path / "inspector-1.key"
    shutil.copy(mission / "inspector-1.key", tls_key)
    tls_key.chmod(0o640)
    with pytest.raises(PermissionError, match="chmod 600"):
        TlsFiles(mission / "ca.crt", mission / "inspector-1.crt", tls_key).check()
