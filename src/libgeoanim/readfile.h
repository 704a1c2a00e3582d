/* readfile.h - reads a whole file into memory (shared by the programs of
 * src/libgeoanim, not by the library). */
#ifndef GEOANIM_READFILE_H
#define GEOANIM_READFILE_H

#include <stddef.h>

/* Reads path into a new buffer (*data, freed by the caller; never NULL on
 * success) of *size bytes.  Returns 0, or -1 with errno set. */
int geoanim_read_file(const char *path, unsigned char **data, size_t *size);

#endif
