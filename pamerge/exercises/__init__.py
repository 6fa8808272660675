"""Self-checking exercises for the course notebooks, one module per lesson topic.

Each lesson has stubs the student fills in place (a function or a few numbers) and, for each, a
checker ``check_<name>(answer)`` from the lesson's module here. A checker never just says "wrong": it
runs the answer on inputs of its own (varied, so that constants typed in fail), compares it with the
library, recognises the usual mistakes (a missing scale, the wrong axis, the mask of the wrong step,
...) and returns a :class:`Feedback` whose text says what is wrong. The hint comes in two steps: the
idea with the first failed try, the steps with the second (or ``check_<name>(answer, hint=True)``). An
answer that calls the library piece it was asked to write does not pass. Reference solutions live in
:mod:`pamerge.exercises.solutions`, out of sight of the notebooks; the checkers do not use them (they
compare with the library), and ``tests/test_notebook_solutions.py`` pastes them into the notebooks' stub
cells to show that a notebook solved in place still passes its tests.

| module | lesson | checkers |
| --- | --- | --- |
| :mod:`~pamerge.exercises.dec_pomdp` | 01 | ``check_information_states``, ``check_velocity_term`` |
| :mod:`~pamerge.exercises.attention` | 02 | ``check_multihead_attention``, ``check_encoder``, ``check_s_prime`` |
| :mod:`~pamerge.exercises.qmix` | 03 | ``check_q_tot`` |
| :mod:`~pamerge.exercises.reward` | 04 | ``check_reward_by_hand`` |
| :mod:`~pamerge.exercises.training` | 05 | ``check_qmix_loss``, ``check_train_episode`` |
| :mod:`~pamerge.exercises.evaluation` | 06 | ``check_paired_difference`` |
| :mod:`~pamerge.exercises.recording` | 07 | ``check_received_weights`` |
| :mod:`~pamerge.exercises.highway` | 08 | ``check_decision_step`` |
| :mod:`~pamerge.exercises.attention_analysis` | 09 | ``check_window_normalise`` |
| :mod:`~pamerge.exercises.safety` | 11 | ``check_safe_distance`` |

Usage in a notebook::

    from pamerge.exercises.attention import check_multihead_attention
    print(check_multihead_attention(my_attention))              # the idea, then the steps
    print(check_multihead_attention(my_attention, hint=True))   # the steps at once
"""

from __future__ import annotations

from pamerge.exercises._feedback import NOT_DONE, Feedback

__all__ = ["Feedback", "NOT_DONE"]
