"""Identification from lab frequency-response tables: one or several modes, iid or
Huber (docs/design.md §5 "Lab tables")."""
