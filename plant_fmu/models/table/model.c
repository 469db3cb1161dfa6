/*
 * model.c - a table FMU of an exported SSP: the bench's own per-step samples, played back.
 *
 * Two uses, chosen by the exporter's config.h (orchestration/export/ssp.py):
 *   - TABLE_ADDS_INPUTS (the sensor): outputs = inputs + the table's row k. In initialization
 *     mode the outputs follow the inputs (row 0), so a master's initialization passes the first
 *     measurement on; from then on doStep(t_k) latches inputs + row k, the measurement of step
 *     k, which the next component receives at t_k+1.
 *   - otherwise (a player, e.g. the plant's external disturbance): outputs = row k at t_k = k h,
 *     whatever the time they are read.
 * The table is resources/table.txt: a first line "rows N columns C", then N rows of C numbers,
 * each in a form that reads back to the same double. Past the last row, the last row holds.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>

#include "model.h"

typedef struct {
    unsigned long rows;
    double *values; /* rows x N_TABLE_COLUMNS */
} Table;

void *model_load_resources(const char *resource_dir, char *message, size_t message_size) {
    char path[4200];
    FILE *file;
    Table *table;
    unsigned long rows = 0, columns = 0, i;
    snprintf(path, sizeof(path), "%stable.txt", resource_dir);
    file = fopen(path, "r");
    if (file == NULL) {
        snprintf(message, message_size, "cannot read the table %s", path);
        return NULL;
    }
    if (fscanf(file, "rows %lu columns %lu", &rows, &columns) != 2 || rows == 0 || rows > 100000000UL
        || columns != N_TABLE_COLUMNS) {
        snprintf(message, message_size, "%s: expected a first line 'rows N columns %d'", path, N_TABLE_COLUMNS);
        fclose(file);
        return NULL;
    }
    table = (Table *)malloc(sizeof(Table));
    if (table == NULL || (table->values = (double *)malloc(rows * columns * sizeof(double))) == NULL) {
        snprintf(message, message_size, "%s: out of memory for %lu rows", path, rows);
        free(table);
        fclose(file);
        return NULL;
    }
    table->rows = rows;
    for (i = 0; i < rows * columns; i++) {
        if (fscanf(file, "%lf", &table->values[i]) != 1) {
            snprintf(message, message_size, "%s: row %lu of %lu is missing or not %d numbers", path,
                     i / columns + 1, rows, N_TABLE_COLUMNS);
            free(table->values);
            free(table);
            fclose(file);
            return NULL;
        }
    }
    fclose(file);
    return table;
}

void model_free_resources(void *resources) {
    Table *table = (Table *)resources;
    free(table->values);
    free(table);
}

/* Row k of the table: k = t / h rounded, never a running sum; the last row past the end. */
static const double *row_at(const Table *table, double t, double h) {
    double k = floor(t / h + 0.5);
    if (k < 0.0) {
        k = 0.0;
    }
    if (k > (double)(table->rows - 1)) {
        k = (double)(table->rows - 1);
    }
    return table->values + (unsigned long)k * N_TABLE_COLUMNS;
}

static void add_or_play(const Table *table, double values[N_VARIABLES], double t) {
    const double *row = row_at(table, t, values[VR_h]);
    int c;
    for (c = 0; c < N_TABLE_COLUMNS; c++) {
#if defined(TABLE_ADDS_INPUTS)
        values[VR_OUTPUTS_FIRST + c] = values[VR_INPUTS_FIRST + c] + row[c];
#else
        values[VR_OUTPUTS_FIRST + c] = row[c];
#endif
    }
}

void model_calculate_values(const void *resources, double values[N_VARIABLES], double time, int before_step) {
#if defined(TABLE_ADDS_INPUTS)
    if (before_step) { /* initialization: the measurement follows its input */
        add_or_play((const Table *)resources, values, time);
    }
#else
    (void)before_step;
    add_or_play((const Table *)resources, values, time);
#endif
}

int model_check_parameters(const void *resources, const double values[N_VARIABLES], char *message,
                           size_t message_size) {
    char text[WMR_REAL_TEXT_SIZE];
    (void)resources;
    if (!(values[VR_h] > 0.0)) {
        snprintf(message, message_size, "h = %s is invalid: expected the table's step > 0 s",
                 wmr_format_real(values[VR_h], text));
        return 1;
    }
    return 0;
}

int model_do_step(const void *resources, double values[N_VARIABLES], double t, double step, char *message,
                  size_t message_size) {
    (void)step;
    (void)message;
    (void)message_size;
#if defined(TABLE_ADDS_INPUTS)
    add_or_play((const Table *)resources, values, t); /* the measurement of step k, latched */
#else
    (void)resources;
    (void)values;
    (void)t;
#endif
    return 0;
}
