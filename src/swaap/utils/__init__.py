"""Small shared utilities: atomic files, hashes, run metadata, logging."""
