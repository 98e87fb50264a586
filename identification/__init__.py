"""Parameter identification from bench data (a later issue)."""
