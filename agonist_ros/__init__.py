"""Ar/Ac angle control of pneumatic musculoskeletal robots."""
