"""The replay viewer: a viser server in its own process (``casog viewer``), reached through the service's
``/viewer/`` proxy (docs/architecture.md lists the modules, docs/viewer.md the whole).

The service's side: ``tickets`` (who may open it), ``paths`` (what an address preselects), ``identity``
(the challenge that proves the viewer is this deployment's, and the proof that a request comes from its
proxy: both sides), ``proxy`` (the HTTP and websocket relay), ``csp`` (the policy that lets viser's page
run its own bundle only), ``process`` (starts it beside ``casog serve``, and stops it with it). What it shows: ``data`` (no viser). The viser
process: ``app`` (server, one session per tab: GUI and reload), ``scene``, ``charts``, ``playback``.
"""
