"""The paper's offline batch baselines (Table 3): BP-AR-HMM (:mod:`.bparhmm`) and ProbS (:mod:`.probs`).

Whole recordings at once, for comparison only: nothing online uses them.
"""
