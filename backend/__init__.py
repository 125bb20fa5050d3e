"""The casog platform service: FastAPI app, ORM, blob store, job queue and worker, policy serving.

The library (``casog``) never imports this package; the service is one user of the library.
"""
