"""The UDP side: the one wire ``codec``, the ``minute_clock`` in its time stamps, the network
``client`` (login, stream, receive into shared memory) and the parts of the ``relay`` server."""
