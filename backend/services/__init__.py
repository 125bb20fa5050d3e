"""The service layer: everything the routes, the worker and the commands do, as plain functions."""
