"""The versions of the protocols the service speaks, for the modules that answer in them (the
tus routes, and the HTTP guard that may answer an upload request before they do)."""

TUS_VERSION = "1.0.0"  #: tus resumable uploads (tus.io protocol 1.0.0)
