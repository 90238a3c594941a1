"""Evaluation like the paper (Sec. V): dataset generation, offline metrics, closed-loop SR, Table 1."""
