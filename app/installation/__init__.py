"""What this installation can run: installed model weights and live workers."""
