"""The one path from frames to a decided warning, shared by the service, the replay and
``analyze``: cycle assembly (:mod:`.cycle`), the estimation pipeline (:mod:`.pipeline`)
and the replay of recorded frames through both (:mod:`.replay`)."""
