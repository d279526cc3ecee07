"""Operator commands: ``asrse3 train`` (the one-host supervisor), ``experiment``, ``status``, ``metrics``,
``plot``, ``router``, ``certs`` and the web viewer. They run the service and read its run folders; no role and no
kernel module imports them (the dispatcher names them as strings)."""
