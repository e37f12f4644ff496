"""Experiments of the paper on our simulator (wiring: the only code outside ``vertiakd/cli`` that may
import ``sim``)."""
