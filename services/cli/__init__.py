"""The ``sarbot`` command line."""
