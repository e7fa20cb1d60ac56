"""``fleet-web``: the riders' web page (a phone, or the clubhouse kiosk) and its small ASGI server.

The server is one Zenoh client of the site (its own credential and role, deploy/) and serves one page without a
JavaScript build step (``static/``). A browser is known by an HttpOnly session cookie; the server keeps the secret
of every ride that browser asked for (protocol 1.1), so only that browser can cancel it, and it streams to each
browser (server-sent events) only its own rides and the live position of their carts.

Modules: :mod:`.course_map` (places, the map image, ``geo:`` through the georeference), :mod:`.words` (ride states
in plain words), :mod:`.rides` (browser sessions and the rides they own: pure, no network), :mod:`.site` (the Zenoh
edge), :mod:`.app` (HTTP routes and the event streams), :mod:`.cli` (the ``fleet-web`` command),
:mod:`.rider` (a small HTTP client of the page's API, used by ``fleet-demo`` and the benchmark).
"""
