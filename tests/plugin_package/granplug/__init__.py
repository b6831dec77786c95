"""granplug: a topopt_gran plugin (an element type and a problem) for the tests."""
