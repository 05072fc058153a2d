"""The ``microfab`` command line and the process launcher."""
