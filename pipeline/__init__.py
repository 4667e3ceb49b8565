"""bb: the bifurcation branch algorithm for globally optimal path planning of manipulators
with one degree of redundancy (algorithm layer; the CLI lives in ``bbcli``)."""

__version__ = "0.1.0"
