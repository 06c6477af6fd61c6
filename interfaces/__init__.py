"""The shared vocabulary: message types, wire encoding, key expressions, frames, Zenoh config."""
