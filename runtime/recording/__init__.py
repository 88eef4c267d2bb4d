"""Vehicle recordings in and out: PCD files, ROS 1 / ROS 2 bags and MCAP, and results as MCAP.

The layers, bottom up:
    fields.py    a cloud's byte layout (PointCloud2 or PCD fields) -> the model's float32 columns
    pcd.py       PCL's PCD files (ascii, binary, binary_compressed), numpy only
    tf.py        a transform tree from /tf, /tf_static or odometry, looked up at any stamp
    bag.py       recordings through `rosbags` (an extra): topics, clouds, poses, one message at
                 a time
    mcap_out.py  results as an MCAP that Foxglove and RViz 2 open (`mcap` and `rosbags`, extras)

Only fields.py and pcd.py are imported by the base runtime; the others import their extras when
they are used, and say which to install when they are missing.
"""
