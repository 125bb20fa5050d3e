"""The replay viewer: a viser server in its own process (``casog viewer``), reached through the service's
``/viewer/`` proxy.

``data`` assembles what it shows (no viser), ``app`` is the viser process, ``proxy`` the service side
(tickets, cookie, HTTP and websocket relay), ``process`` starts it beside ``casog serve``.
"""
