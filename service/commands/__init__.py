"""One module per `scanlines` sub-command.

Each module defines ``register(subparsers)`` which adds its parser and sets
``func`` (called with the parsed namespace; returns the exit status). Modules
import heavy libraries inside ``func`` so ``scanlines --help`` stays fast.
"""
