"""What only the service on the truck does: the runtime loop (:mod:`.runtime`) over the
bus (:mod:`.busio`), its output frames and status (:mod:`.outputs`, :mod:`.status`),
start-up warm-up and scheduling (:mod:`.warmup`, :mod:`.scheduling`), the recorder and
the live Foxglove server (:mod:`.recorder`, :mod:`.foxglove_live`), and systemd's
notifications (:mod:`.notify`)."""
