"""Stored motion knowledge and its transfer to new tasks (Lunde & Balchen 1989, §3.2): the
IDW estimate (:mod:`.idw`), learned tasks and their checks (:mod:`.tasks`), the store's
logic and index (:mod:`.store`) and its SQLite file (:mod:`.persistence`)."""
