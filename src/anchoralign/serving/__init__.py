"""Serving a policy over a websocket, wire-compatible with openpi (`openpi-client`'s
`WebsocketClientPolicy` drives it unchanged), and the client the evaluation uses for `policy=ws://`.

Floor: above models (the server loads policies through models.artefact), below evaluation (whose
rollouts import the client). `wire` is the frame format, `server` the server, `client` the client.
"""
