"""The parts of the relay server (``rinions.relay`` is the server itself): ``state`` (groups and
registrants, sans-I/O), ``config`` (config file, allow list), ``datalog`` (the ``-ld`` data log)."""
