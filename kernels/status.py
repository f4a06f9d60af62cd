"""Robot status codes, the values of the ``alive`` field."""

# Robot status (the ``alive`` field). GONE: no robot in this slot (removed, or capacity not
# yet used): nothing senses or hits it. ACTIVE: a working robot. STOPPED: failed in place:
# it neither moves nor observes, its beacon is dark (no camera sees it), but it is still a
# sonar echo and an obstacle, and pucks do not respawn on it. Counts and shares are over
# ACTIVE robots.
GONE = 0
ACTIVE = 1
STOPPED = 2
