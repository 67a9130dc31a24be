"""The parts of the relay server (``rinions.relay`` is the server itself and its CLI).

``state`` (groups and registrants, sans-I/O) with ``stats`` (counters); ``server``
(RelayServer); the data-port engines ``ports`` (Python, asyncio) and ``relay_native`` (the only
caller of the relay's C); ``config`` (config file, allow list); ``datalog`` (the ``-ld`` log).
"""
