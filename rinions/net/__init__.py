"""The UDP side: the one wire ``codec`` (rules and Python reference in ``codec`` and its parts
``codec_header``, ``codec_joints``, ``codec_log``; the C engine behind ``codec_native``), the
``minute_clock`` in its time stamps, the network ``client`` (login, stream, receive into shared
memory) and the parts of the ``relay`` server."""
