"""Foundation: geometry (SE3, cameras), the frozen records and their Arrow schemas, the errors.

Imports nothing else of te-label. Everything above may import it.
"""
