"""Deployment: the real pool (docs/deploy.md).

``wire`` holds the versioned wire formats (pure encode/decode, no sockets), ``link`` the UDP
and serial transports that carry them. See docs/wire.md for the byte layouts.

Nothing is imported here, so ``import shoal.deploy.<module>`` pulls in only what that module
needs (``wire`` and ``link`` need the ``deploy`` extra: ``pip install -e '.[deploy]'``).
"""
