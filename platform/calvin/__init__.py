"""CALVIN's symbolic core: the task rule table, the symbolic state, and the evaluation
sequences. Pure Python and numpy: used by the play table, the official calvin_env adapter and
the chain protocol alike, so every part of the project applies CALVIN's rules the same way."""
