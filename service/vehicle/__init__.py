"""The vehicle: its parameter file's tables (:mod:`.params`), the 8-DOF
tractor-semitrailer model and its forces (:mod:`.model`, MODEL.md §2–4), and the
figures derived from them (:mod:`.derived`: static loads, rollover threshold)."""
