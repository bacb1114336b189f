"""``formation sweep``: sweep files and their runs (:mod:`.spec`), running them (:mod:`.run`) and
``results.csv`` with its summary (:mod:`.results`)."""
