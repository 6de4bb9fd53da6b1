"""pickreach's LCM messages (issue 23): the ``.lcm`` definitions here and the Python that
``lcm-gen -p`` makes of them in ``pickreach_lcm/`` (committed; ``make lcm-gen`` regenerates
it). They use Drake's ``lcmt_header`` for seq, utime and frame_name."""
