"""Work that spans domains: job runners, what follows a training, the Train chain,
and the one path that refreshes stored predictions. Domain services stay leaves below
this layer; routes and worker tasks call into it."""
