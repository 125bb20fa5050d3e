"""casog: learn autonomous guidewire delivery from human demonstrations with CASOG offline RL."""

__version__ = "0.1.0"
