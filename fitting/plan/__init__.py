"""Planning the identification sweep: the Cramér–Rao prediction and the search
(docs/design.md §17)."""
