"""Small real services used by the multi-process tests (they run as their own OS processes)."""
