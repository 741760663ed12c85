"""wakeline for Python: the wire schema as dataclasses, the keyspace, a zenoh client, trial files
as columns, and ``wakeline-monitor``.

    import wakeline
    with wakeline.connect() as wl:                     # the demo: peer, tcp/127.0.0.1:17447
        for info in wl.trials():
            trial = wakeline.read_trial(wl.fetch(info.robot, info.name))

The package's version is the wire schema's (``schema/SCHEMA.md``): it reads exactly the message
versions in :data:`wakeline.schema.VERSIONS`.
"""

__version__ = "0.1.16"

from . import keys, schema  # noqa: E402
from .schema import DecodeError, decode, decode_sample  # noqa: E402
from .trial import Trial, TrialFileError, read_trial  # noqa: E402


def connect(*args, **kwargs):
    """Opens a session on the wakeline network; see :func:`wakeline.client.connect`."""
    from .client import connect as _connect
    return _connect(*args, **kwargs)


__all__ = ["__version__", "keys", "schema", "DecodeError", "decode", "decode_sample", "Trial",
           "TrialFileError", "read_trial", "connect"]
