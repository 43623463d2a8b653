"""One request to refocus, whichever way it comes (HTTP JSON, CLI flags, batch
manifest): its rules, its JSON schema, and the plan it gives.

May import: the layers below (errors, system, model, files, opencl, engines,
correlation, volumes).
"""
