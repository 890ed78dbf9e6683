"""The real arm: wire codec (:mod:`.protocol`), serial link, typed client and backend.

The only package that touches bytes of the arm; the supervisor reaches it through
``myarm_hil.backend.open_backend``.
"""
