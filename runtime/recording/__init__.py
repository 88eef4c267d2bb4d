"""Vehicle recordings in and out: PCD files, ROS 1 / ROS 2 bags and MCAP, and results as MCAP.

The layers, bottom up:
    fields.py    a cloud's byte layout (PointCloud2 or PCD fields) -> the model's float32 columns
    pcd.py       PCL's PCD files (ascii, binary, binary_compressed), numpy only; lzf.py decodes
                 the compressed data
    tf.py        a transform tree from /tf, /tf_static or odometry, looked up at any stamp
    bag.py       recordings through `rosbags` (an extra): topics, clouds, poses, one message at
                 a time
    mcap_out.py  results as an MCAP that Foxglove and RViz 2 open (`mcap` and `rosbags`, extras)
    results.py   a stream's answers on a recording written through mcap_out.py

Everything up to bag.py imports with numpy alone (bag.py imports rosbags when a recording is
opened, and says which extra to install when it is missing); mcap_out.py and results.py need
the `ros` extra to import.
"""
