"""Closed-loop laws register here (filled by the controllers issue)."""
