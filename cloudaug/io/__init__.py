"""Input readers and writers: frames (video / folder), pose files, depth files, intrinsics."""
