"""The one wire encoding: MessagePack via msgspec, the type named in the encoding.

Every payload is the msgpack encoding of a tagged Struct from messages.py, and
the Zenoh encoding string is `application/msgpack;objservo/<TypeName>`, so a
tool that knows nothing of Python (a recorder, Foxglove) can tell the type of a
sample without decoding it.

Decoding validates everything: the encoding names the expected type, the
payload's own tag agrees, every field is present and typed, finite numbers are
finite, arrays have their shape and a bounded size.  Any failure raises
`DecodeError` naming the key and the problem; nothing else escapes.
"""

from __future__ import annotations

from typing import TypeVar

import msgspec

from interfaces.messages import MAX_IMAGE_BYTES, MESSAGE_TYPES, Header

ENCODING_PREFIX = "application/msgpack;objservo/"
# A payload can hold one image plus a little framing; anything bigger is refused
# before msgspec sees it.
MAX_PAYLOAD_BYTES = MAX_IMAGE_BYTES + 64 * 1024

M = TypeVar("M", bound=msgspec.Struct)

_TYPES_BY_NAME: dict[str, type[msgspec.Struct]] = {t.__name__: t for t in MESSAGE_TYPES}


def _encode_extra(value: object) -> object:
    """numpy scalars (np.float64, np.int32...) go on the wire as the Python numbers they are."""
    item = getattr(value, "item", None)
    if item is not None and type(value).__module__ == "numpy":
        result = item()
        if isinstance(result, (int, float, bool)):
            return result
    raise TypeError(f"cannot encode {type(value).__name__}")


_ENCODER = msgspec.msgpack.Encoder(enc_hook=_encode_extra)
_DECODERS: dict[type, msgspec.msgpack.Decoder] = {
    t: msgspec.msgpack.Decoder(t) for t in MESSAGE_TYPES
}


class DecodeError(ValueError):
    """A payload that is not a valid message of the expected type."""

    def __init__(self, key: str, problem: str) -> None:
        super().__init__(f"{key}: {problem}")
        self.key = key
        self.problem = problem


class EncodeError(ValueError):
    """A message that must not be sent (a NaN, a wrong shape...)."""


def type_name(message_type: type[msgspec.Struct]) -> str:
    return message_type.__name__


def encoding_for(message_type: type[msgspec.Struct]) -> str:
    return ENCODING_PREFIX + type_name(message_type)


def message_type_for(encoding: str) -> type[msgspec.Struct] | None:
    """The message type an encoding string names, or None."""
    if not encoding.startswith(ENCODING_PREFIX):
        return None
    return _TYPES_BY_NAME.get(encoding[len(ENCODING_PREFIX) :])


def encode(message: msgspec.Struct) -> bytes:
    """Encode a message, refusing one its own decoder would reject.

    msgspec checks constraints only when decoding, so the check is a decode of
    what was just encoded: cheap (µs for control messages, a memcpy for an
    image) and it makes "a NaN never leaves a process" a property of the wire.
    """
    message_type = type(message)
    decoder = _DECODERS.get(message_type)
    if decoder is None:
        raise EncodeError(f"{message_type.__name__} is not a registered message type")
    try:
        payload = _ENCODER.encode(message)
    except (TypeError, OverflowError) as error:
        raise EncodeError(f"refusing to send {message_type.__name__}: {error}") from None
    try:
        decoder.decode(payload)
    except msgspec.ValidationError as error:
        raise EncodeError(f"refusing to send {message_type.__name__}: {_explain(error)}") from None
    return payload


def decode(payload: bytes | bytearray | memoryview, expected: type[M], *, key: str = "?",
           encoding: str | None = None) -> M:
    """Decode and validate one payload as `expected`; raise DecodeError otherwise."""
    decoder = _DECODERS.get(expected)
    if decoder is None:
        raise DecodeError(key, f"{expected.__name__} is not a registered message type")
    if encoding is not None and encoding != encoding_for(expected):
        raise DecodeError(key, f"encoding {encoding!r} is not {encoding_for(expected)!r}")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise DecodeError(key, f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        return decoder.decode(payload)  # type: ignore[no-any-return]
    except msgspec.ValidationError as error:
        raise DecodeError(key, f"invalid {expected.__name__}: {_explain(error)}") from None
    except msgspec.DecodeError as error:
        raise DecodeError(key, f"not msgpack for {expected.__name__}: {error}") from None
    except (ValueError, TypeError, OverflowError, RecursionError, MemoryError) as error:
        raise DecodeError(key, f"undecodable {expected.__name__}: {error!r}") from None


def _header_decoder(message_type: type[msgspec.Struct]) -> msgspec.msgpack.Decoder:
    stamps = msgspec.defstruct(f"{message_type.__name__}Header", [("header", Header)], tag=message_type.__name__)
    return msgspec.msgpack.Decoder(stamps)


# The header alone, the rest of the payload skipped unread (a 900 KB image's data is never copied).
_HEADER_DECODERS: dict[type, msgspec.msgpack.Decoder] = {t: _header_decoder(t) for t in MESSAGE_TYPES
                                                          if "header" in t.__struct_fields__}


def decode_header(payload: bytes | bytearray | memoryview, expected: type[msgspec.Struct], *,
                  key: str = "?") -> Header:
    """Only the Header of a payload of type `expected` (its tag checked); DecodeError otherwise.

    For observers that need the stamps of every message but not their content
    (latency probes, a recorder's index); a component acting on a message uses `decode`.
    """
    decoder = _HEADER_DECODERS.get(expected)
    if decoder is None:
        raise DecodeError(key, f"{expected.__name__} is not a registered message type with a header")
    try:
        return decoder.decode(payload).header  # type: ignore[no-any-return]
    except msgspec.ValidationError as error:
        raise DecodeError(key, f"invalid {expected.__name__} header: {_explain(error)}") from None
    except (msgspec.DecodeError, ValueError, TypeError, OverflowError, RecursionError, MemoryError) as error:
        raise DecodeError(key, f"not msgpack for {expected.__name__}: {error}") from None


def _explain(error: msgspec.ValidationError) -> str:
    text = str(error)
    if "1000000000000000.0" in text or "1e+15" in text:
        text += " (NaN and infinities are rejected: finite numbers only)"
    return text
