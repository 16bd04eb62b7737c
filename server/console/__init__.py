"""The browser console's server side: the front end's build served at ``/``."""
