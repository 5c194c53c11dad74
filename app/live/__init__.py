"""Live runs: frames from a replay or cameras (:mod:`.source`), the frame loop (:mod:`.loop`) and
the ZeroMQ stream of its predictions (:mod:`.stream`)."""
