"""Operator tools: the Zenoh router, topic echo, e-stop."""
