"""roughlog edge: everything that runs on the vehicle.

Data flow: drivers -> timeline -> segments -> sections -> storage -> upload.
"""
