"""See what the hand feels: episode traces, Rerun recordings, MP4 videos and PNG plots.

`trace.collect_trace` steps one episode and keeps it as NumPy; `recording.write_recording`
writes it as a Rerun `.rrd`; `video.render_video` renders an MP4 with MuJoCo's offscreen
renderer; `plots` draws training curves, Chamfer bands per method and results tables.
"""
