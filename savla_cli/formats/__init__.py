"""The data formats artifacts are made of, each written and read in one place: LIBERO
demonstrations in HDF5 (`demos`) and which way up their frames' rows run (`orientation`),
LeRobot datasets (`lerobot`) and MP4 video (`video`), rerender artifacts (`rerendered`),
features artifacts (`features`), and export folders with the check that a rebuild reproduces one
(`export`). Nothing here imports the simulator layer; it builds on `orientation` and `demos`.
"""
