"""Typed decoding errors. Every one is a `ValueError`, so a node can catch `SchemaError` once,
count it and go on; the subclass says what was wrong."""


class SchemaError(ValueError):
    """Base of every error raised while decoding or validating a message."""


class WrongIdentifierError(SchemaError):
    """The envelope's `identifier` is not ours: not a Persephone handover message."""


class UnsupportedVersionError(SchemaError):
    """The envelope's `schema_version` has a major version this decoder does not implement."""


class MalformedMessageError(SchemaError):
    """The bytes are not valid msgpack, are truncated, or do not match the message model."""


class OversizedMessageError(SchemaError):
    """The message, or an array inside it, is larger than the decoder's bounds allow."""


class UnknownKindError(SchemaError):
    """The envelope names a payload `kind` this decoder does not know."""


class SignatureError(SchemaError):
    """A signed message failed its check: unsigned where a signature is required, signed by an
    unknown key, or a signature that does not match the bytes. `reason` is a short stable name
    (`unsigned_bundle`, `unknown_signing_key`, `bad_signature`, ...) for logs and counters."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
