"""exotwin planning service: a thin shell over :mod:`twin` and :mod:`patients`."""
