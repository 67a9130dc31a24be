"""Fake ``openni.utils``: the real exception classes and the ctypes-int ``CEnum``."""

import ctypes


class InitializationError(Exception):
    pass


class OpenNIError(Exception):
    def __init__(self, code, message, logfile):
        self.code = code
        self.logfile = logfile
        Exception.__init__(self, code, message, logfile)


class NiteError(Exception):
    def __init__(self, code):
        Exception.__init__(self, code)


class CEnumMeta(type(ctypes.c_int)):
    """Turns the ``_names_`` table into class attributes that are instances (like the real)."""

    def __new__(mcs, name, bases, namespace):
        cls = super().__new__(mcs, name, bases, namespace)
        names = namespace.get("_names_", {})
        for member, value in names.items():
            setattr(cls, member, cls(value))
        cls._values_ = {v: k for k, v in names.items()}
        return cls


class CEnum(ctypes.c_int, metaclass=CEnumMeta):
    """A ctypes int whose members are class attributes, compared by value (like the real)."""

    _names_: dict = {}

    def __repr__(self):
        return f"{type(self).__name__}.{self._values_.get(self.value, self.value)}"

    def __int__(self):
        return int(self.value)

    def __index__(self):
        return int(self)

    def __eq__(self, other):
        return int(self) == int(other)

    def __ne__(self, other):
        return int(self) != int(other)

    def __hash__(self):
        return hash(int(self))
