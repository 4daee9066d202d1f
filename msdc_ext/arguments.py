"""Command-line parsing shared by `python -m msdc_ext` and the benchmark scripts: a parser whose
errors are one line, and argument types that range-check numbers when the flags are parsed, so
that a bad value is refused before any work, with the flag's name."""
import argparse
import math
import re

__all__ = ["OneLineErrorParser", "integer", "POSITIVE_INT", "NON_NEGATIVE_INT", "MULTIPLE_OF_32", "positive_float",
           "image_size"]


class OneLineErrorParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line, `<prog>: <message>`, with exit code 2 (argparse's
    own code), without the usage text before it; --help still shows the usage."""

    def error(self, message):
        self.exit(2, f"{self.prog}: {message}\n")


def integer(minimum, multiple=1, expected=None):
    """An argparse type: an int of at least `minimum` and a multiple of `multiple`."""
    expected = expected or f"an integer >= {minimum}"

    def parse(text):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
        if value < minimum or value % multiple:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {value}")
        return value

    return parse


POSITIVE_INT = integer(1, expected="a positive integer")
NON_NEGATIVE_INT = integer(0, expected="an integer >= 0")
MULTIPLE_OF_32 = integer(32, 32, expected="a positive multiple of 32")


def positive_float(text):
    """An argparse type: a finite number above 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive finite number, got {text}")
    return value


def image_size(text):
    """An argparse type: HxW, two positive integers (an image's height and width), as a tuple."""
    match = re.fullmatch(r"([0-9]+)[xX]([0-9]+)", text)
    if match is None or 0 in (int(match[1]), int(match[2])):
        raise argparse.ArgumentTypeError(f"expected HxW, two positive integers such as 384x1248, got {text!r}")
    return int(match[1]), int(match[2])
