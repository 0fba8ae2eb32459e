"""Identification from time-domain sweep recordings: the chain, the start, the fit, its
batch and its derivatives (docs/design.md §10, §11 "The time-domain fit")."""
