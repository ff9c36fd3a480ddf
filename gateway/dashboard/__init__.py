"""`rodfeed dashboard`: the operators' web page (interfaces §12), a process of its own.

The daemon serves no HTTP; this is an MQTT client of the broker that pushes what the
rigs publish to browsers with server-sent events. Modules, pure first:

* `fields`    — reading the gateway's JSON tolerantly (units in names, unknown fields);
* `words`     — what the gateway's reasons and events mean, in words;
* `guide_view`— the commissioning guide's retained progress, as the page shows it;
* `model`     — `Dashboard`: every rig seen on the broker, fed message by message;
* `auth`      — the operator's password hash (scrypt), sessions, CSRF, login limits;
* `hosts`     — the Host and Origin the page answers (`[dashboard] allowed_hosts`);
* `actions`   — the commands the page may send (abort, feed, unload, teach);
* `mqtt_side` — `BrokerWatch`: the broker's messages into the model, reconnecting;
* `server`    — the aiohttp application: the page, the event streams, the login;
* `app`       — `serve`: the process (`rodfeed dashboard`), and `--hash-password`;
* ``static/`` — the page: plain HTML, CSS and JS (no build step, nothing from the net).
"""
