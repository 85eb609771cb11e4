"""The road as the estimate sees it: the International Roughness Index of a profile
(:mod:`.iri`) and the running road statistics of a drive (:mod:`.roadstats`)."""
