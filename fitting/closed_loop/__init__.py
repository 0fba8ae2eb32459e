"""Identification from closed-loop telemetry through the loop simulator (docs/design.md
§15)."""
