"""Command-line number types shared by the commands (argparse ``type=``): the error says
the range and the text given, where argparse would print its own "invalid NAME value"."""

import argparse
import math


def number(text):
    """float(text), NaN when it is no number (a range check then refuses it)."""
    try:
        return float(text)
    except ValueError:
        return math.nan


def positive(text):
    """A finite number > 0."""
    value = number(text)
    if not 0.0 < value < math.inf:
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


def finite(text):
    """Any finite number."""
    value = number(text)
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value


def within(lo, hi, unit="", open_ends=False):
    """The type of a number in lo..hi (lo < x < hi when ``open_ends``); ``unit`` ends
    the range in the message (e.g. " Hz")."""
    ends = f"({lo:g}, {hi:g}){unit}" if open_ends else f"{lo:g}..{hi:g}{unit}"

    def parse(text):
        value = number(text)
        if not (lo < value < hi if open_ends else lo <= value <= hi):
            raise argparse.ArgumentTypeError(f"must lie in {ends}, got {text!r}")
        return value

    return parse
