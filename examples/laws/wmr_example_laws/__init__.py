"""Example control laws for wmr-cosim that live outside the bench's package (docs/laws.md)."""
