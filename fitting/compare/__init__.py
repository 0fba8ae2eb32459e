"""The identified phase delay held against the online compensator's reading
(docs/design.md §1, §11)."""
