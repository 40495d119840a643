"""Adapters that plug pointenet modules into other detection frameworks (optional dependencies)."""
