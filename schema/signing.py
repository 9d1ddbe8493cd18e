"""Ed25519 signatures on handover bundles (schema 1.1, `SignedBundle`; docs/security.md).

The Explorer encodes its `HandoverBundle` as usual, signs `SIGNING_DOMAIN + those bytes` and
sends both in a `SignedBundle`. The Inspector checks the signature against the public key it was
given *before* it decodes the inner bytes, so a forged or altered bundle is never parsed past
its envelope. The domain prefix keeps a bundle signature from being valid for anything else the
same key might ever sign. The bundle pins every map tile by sha256, so a verified bundle
authenticates its chunks too: each fetched chunk must hash to the value the bundle names.

Keys are PEM files: the private key PKCS#8, the public key SubjectPublicKeyInfo, as
`openssl genpkey -algorithm ed25519` and `openssl pkey -pubout` write them
(deploy/tls/make-certs makes both).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from schema import codec
from schema.errors import SignatureError
from schema.messages import HandoverBundle, SignedBundle

SIGNING_DOMAIN = b"persephone.handover.bundle.v1\x00"
ALGORITHM = "ed25519"


def check_private_file(path: Path) -> None:
    """Refuse a private key file that its group or others may read or write: a key anyone on
    the robot can read is no longer private (make-certs writes them mode 600)."""
    mode = Path(path).stat().st_mode & 0o777
    if mode & 0o077:
        raise PermissionError(f"{path}: private key is mode {mode:03o}, readable beyond its owner: chmod 600 {path}")


def load_private_key(path: Path) -> Ed25519PrivateKey:
    """The Explorer's signing key from a PEM file (unencrypted PKCS#8), mode 600 or stricter."""
    check_private_file(path)
    key = serialization.load_pem_private_key(Path(path).read_bytes(), password=None)
    if not isinstance(key, Ed25519PrivateKey):
        raise ValueError(f"{path}: not an Ed25519 private key ({type(key).__name__})")
    return key


def load_public_key(path: Path) -> Ed25519PublicKey:
    """A verifying key from a PEM file (SubjectPublicKeyInfo)."""
    key = serialization.load_pem_public_key(Path(path).read_bytes())
    if not isinstance(key, Ed25519PublicKey):
        raise ValueError(f"{path}: not an Ed25519 public key ({type(key).__name__})")
    return key


def key_id(key: Ed25519PublicKey | Ed25519PrivateKey) -> str:
    """First 16 hex digits of sha256 of the raw 32-byte public key: names the key in logs and
    lets a receiver tell 'signed by another key' from 'altered'."""
    public = key.public_key() if isinstance(key, Ed25519PrivateKey) else key
    raw = public.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()[:16]


def sign(bundle_blob: bytes, key: Ed25519PrivateKey) -> SignedBundle:
    """Wrap an encoded `handover_bundle` message in its signature."""
    return SignedBundle(
        bundle=bytes(bundle_blob),
        algorithm=ALGORITHM,
        key_id=key_id(key),
        signature=key.sign(SIGNING_DOMAIN + bytes(bundle_blob)),
    )


def verify(signed: SignedBundle, trusted: Ed25519PublicKey | Iterable[Ed25519PublicKey]) -> codec.Decoded:
    """Check the signature against the trusted key(s) (several during a key rotation), then
    decode the inner bundle. Raises `SignatureError` (its `reason` says which check failed) or,
    for correctly signed bytes that are not a bundle, another `SchemaError`."""
    keys = {key_id(k): k for k in ([trusted] if isinstance(trusted, Ed25519PublicKey) else trusted)}
    if signed.algorithm != ALGORITHM:
        raise SignatureError("unsupported_algorithm", f"{signed.algorithm!r}, expected {ALGORITHM!r}")
    key = keys.get(signed.key_id)
    if key is None:
        raise SignatureError("unknown_signing_key", f"signed by key {signed.key_id}, trusted: {sorted(keys) or 'none'}")
    try:
        key.verify(signed.signature, SIGNING_DOMAIN + signed.bundle)
    except InvalidSignature:
        raise SignatureError(
            "bad_signature", f"signature does not match the {len(signed.bundle)} signed bytes (key {signed.key_id})"
        ) from None
    return codec.decode(signed.bundle, expected_kind=HandoverBundle)
