"""The web process: the FastAPI app, the control loop it owns, the records and the streams.

It never imports app.cli (tests/test_layers.py); app/cli/serve.py is the one way in from the
command line."""
