"""``formation report``: the paper's study (:mod:`.study`), its claims, tables and report
(:mod:`.report`) and figures (:mod:`.figures`)."""
