"""Posteriors over sweep fits: emcee on the exact likelihood or its checked quartic
surrogate (docs/design.md §5 "Posterior", §11)."""
