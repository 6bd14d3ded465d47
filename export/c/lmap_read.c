/*
 * lmap_read: print a landmark map file (.lmap) using nothing but libsqlite3 and the C standard library.
 *
 * It is the proof that the map is portable: everything it reads is documented in docs/map-format.md,
 * and tests/test_c_reader.py compiles it and compares its output with the Python reader's.
 *
 * Build (Debian: apt-get install gcc libc6-dev libsqlite3-dev):
 *     cc -std=c99 -O2 -Wall -Wextra -o lmap_read lmap_read.c -lsqlite3
 * Run:
 *     ./lmap_read map.lmap
 *
 * Output: one record per line, fields separated by single spaces, numbers with 6 decimals:
 *     format landmark-map <schema_version>
 *     units <metres|unscaled>
 *     counts cameras <n> keyframes <n> landmarks <n> views <n> points <n> patches <n> edges <n>
 *     keyframe <id> <name> index <i> position <x> <y> <z>                (camera centre from world_from_cam)
 *     landmark <id> <kind> center <x> <y> <z> extent <a> <b> <c> axis0 <x> <y> <z> normal <x> <y> <z>|none
 *              size <s> num_views <n> views <n> points <n> patches <n> colour <name>   (one line)
 *     edge <kind> <a> <b> weight <w> distance <d> offset_a <x> <y> <z>
 * Exit codes: 0 ok; 1 not a readable landmark map (missing, truncated, damaged, or a NULL where the format has
 * a value); 2 usage; 3 a major schema version this reader does not know. Every refusal is one line on stderr.
 */

#include <sqlite3.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define SUPPORTED_MAJOR 1

static sqlite3 *db;

static void fail(int code, const char *what, const char *detail)
{
    fprintf(stderr, "lmap_read: %s%s%s\n", what, detail ? ": " : "", detail ? detail : "");
    if (db)
        sqlite3_close(db);
    exit(code);
}

static sqlite3_stmt *prepare(const char *sql)
{
    sqlite3_stmt *statement = NULL;
    if (sqlite3_prepare_v2(db, sql, -1, &statement, NULL) != SQLITE_OK)
        fail(1, "not a readable landmark map", sqlite3_errmsg(db));
    return statement;
}

/* The file before SQLite sees it: an SQLite header, and at least the pages the header counts (SQLite would
 * otherwise read a truncated file as far as it goes). The same test as export/topomap.py's _check_file. */
static void check_file(const char *path)
{
    unsigned char header[100];
    char detail[160];
    FILE *file = fopen(path, "rb");
    if (file == NULL)
        fail(1, "cannot open", path);
    size_t got = fread(header, 1, sizeof header, file);
    long size = fseek(file, 0, SEEK_END) == 0 ? ftell(file) : -1;
    fclose(file);
    if (size <= 0)
        fail(1, "not a landmark map", "empty or unreadable file");
    if (got < 16 || memcmp(header, "SQLite format 3", 16) != 0)
        fail(1, "not a landmark map", got < 16 ? "truncated before the end of the SQLite header"
                                                 : "not an SQLite file");
    if (got < sizeof header)
        fail(1, "truncated map file", "shorter than the 100-byte SQLite header");
    long page_size = (header[16] << 8) | header[17];
    if (page_size == 1)
        page_size = 65536;
    if (page_size < 512 || (page_size & (page_size - 1)) != 0)
        fail(1, "damaged map file", "the SQLite header's page size is not a power of two from 512 to 65536");
    uint32_t page_count = ((uint32_t)header[28] << 24) | ((uint32_t)header[29] << 16) | ((uint32_t)header[30] << 8)
                          | header[31];
    int count_valid = memcmp(header + 24, header + 92, 4) == 0; /* written by the same change as the file */
    if (count_valid && page_count > 0 && (double)size < (double)page_count * (double)page_size) {
        snprintf(detail, sizeof detail, "%ld bytes, its header says %.0f", size, (double)page_count * page_size);
        fail(1, "truncated map file", detail);
    }
    if (size % page_size != 0) {
        snprintf(detail, sizeof detail, "%ld bytes is not a whole number of %ld-byte pages", size, page_size);
        fail(1, "truncated or damaged map file", detail);
    }
}

/* One step of a statement; a damaged file fails here, not silently. */
static int step(sqlite3_stmt *statement)
{
    int rc = sqlite3_step(statement);
    if (rc != SQLITE_ROW && rc != SQLITE_DONE)
        fail(1, "not a readable landmark map", sqlite3_errmsg(db));
    return rc == SQLITE_ROW;
}

static long long query_int(const char *sql)
{
    sqlite3_stmt *statement = prepare(sql);
    long long value = step(statement) ? sqlite3_column_int64(statement, 0) : 0;
    sqlite3_finalize(statement);
    return value;
}

/* Blobs are little-endian whatever the host is: assemble the bits explicitly. */
static double le_float64(const unsigned char *bytes)
{
    uint64_t bits = 0;
    double value;
    for (int i = 7; i >= 0; --i)
        bits = (bits << 8) | bytes[i];
    memcpy(&value, &bits, sizeof value);
    return value;
}

/* A text column that the format says is never NULL: refuse the file rather than print "(null)" or crash. */
static const char *text(sqlite3_stmt *statement, int column, const char *what)
{
    const char *value = (const char *)sqlite3_column_text(statement, column);
    if (value == NULL)
        fail(1, "not a valid landmark map: NULL text", what);
    return value;
}

/* A number column that is never NULL (sqlite3_column_double would read NULL as 0). */
static void require(sqlite3_stmt *statement, int first, int last, const char *what)
{
    for (int column = first; column <= last; ++column)
        if (sqlite3_column_type(statement, column) == SQLITE_NULL)
            fail(1, "not a valid landmark map: NULL value", what);
}

/* Element i of a float64 blob column, after checking the blob has exactly `count` elements. */
static const unsigned char *float64_blob(sqlite3_stmt *statement, int column, int count, const char *what)
{
    const unsigned char *bytes = sqlite3_column_blob(statement, column);
    if (bytes == NULL || sqlite3_column_bytes(statement, column) != 8 * count)
        fail(1, "blob of the wrong size", what);
    return bytes;
}

static void print_meta(void)
{
    char format[64] = "", version[32] = "", units[32] = "";
    sqlite3_stmt *statement = prepare("SELECT key, value FROM meta WHERE key IN ('format', 'schema_version', 'units')");
    while (step(statement)) {
        const char *key = (const char *)sqlite3_column_text(statement, 0);
        const char *value = (const char *)sqlite3_column_text(statement, 1);
        if (!key || !value)
            continue;
        if (strcmp(key, "format") == 0)
            snprintf(format, sizeof format, "%s", value);
        else if (strcmp(key, "schema_version") == 0)
            snprintf(version, sizeof version, "%s", value);
        else
            snprintf(units, sizeof units, "%s", value);
    }
    sqlite3_finalize(statement);
    if (strcmp(format, "landmark-map") != 0)
        fail(1, "not a landmark map", "meta format is not landmark-map");
    /* PRAGMA user_version = MAJOR * 1000 + MINOR; any minor of a known major is readable. */
    long long user_version = query_int("PRAGMA user_version");
    if (user_version / 1000 != SUPPORTED_MAJOR) {
        fprintf(stderr, "lmap_read: map schema version %s (user_version %lld) is not supported: "
                        "this reader reads major version %d\n", version, user_version, SUPPORTED_MAJOR);
        sqlite3_close(db);
        exit(3);
    }
    printf("format %s %s\n", format, version);
    printf("units %s\n", units);
    printf("counts cameras %lld keyframes %lld landmarks %lld views %lld points %lld patches %lld edges %lld\n",
           query_int("SELECT COUNT(*) FROM cameras"), query_int("SELECT COUNT(*) FROM keyframes"),
           query_int("SELECT COUNT(*) FROM landmarks"), query_int("SELECT COUNT(*) FROM landmark_views"),
           query_int("SELECT COUNT(*) FROM landmark_points"), query_int("SELECT COUNT(*) FROM patches"),
           query_int("SELECT COUNT(*) FROM landmark_edges"));
}

static void print_keyframes(void)
{
    sqlite3_stmt *statement = prepare(
        "SELECT keyframe_id, name, frame_index, world_from_cam FROM keyframes ORDER BY keyframe_id");
    while (step(statement)) {
        /* world_from_cam: 16 float64, row-major 4x4; the camera centre is the last column. */
        const unsigned char *pose = float64_blob(statement, 3, 16, "keyframes.world_from_cam");
        const char *name = text(statement, 1, "keyframes.name");
        require(statement, 0, 2, "keyframes");
        printf("keyframe %lld %s index %lld position %.6f %.6f %.6f\n", sqlite3_column_int64(statement, 0), name,
               sqlite3_column_int64(statement, 2),
               le_float64(pose + 8 * 3), le_float64(pose + 8 * 7), le_float64(pose + 8 * 11));
    }
    sqlite3_finalize(statement);
}

static void print_landmarks(void)
{
    sqlite3_stmt *statement = prepare(
        "SELECT l.landmark_id, l.kind, l.center_x, l.center_y, l.center_z, l.extent_x, l.extent_y, l.extent_z, "
        "       l.axes, l.normal_x, l.normal_y, l.normal_z, l.size, l.num_views, l.colour_name, "
        "       (SELECT COUNT(*) FROM landmark_views v WHERE v.landmark_id = l.landmark_id), "
        "       (SELECT COUNT(*) FROM landmark_points p WHERE p.landmark_id = l.landmark_id), "
        "       (SELECT COUNT(*) FROM patches q WHERE q.landmark_id = l.landmark_id) "
        "FROM landmarks l ORDER BY l.landmark_id");
    while (step(statement)) {
        /* axes: 9 float64, row-major 3x3 whose columns are the box axes: axis 0 = elements 0, 3, 6. */
        const unsigned char *axes = float64_blob(statement, 8, 9, "landmarks.axes");
        const char *kind = text(statement, 1, "landmarks.kind");
        const char *colour = text(statement, 14, "landmarks.colour_name");
        require(statement, 0, 7, "landmarks");
        require(statement, 12, 13, "landmarks");
        printf("landmark %lld %s center %.6f %.6f %.6f extent %.6f %.6f %.6f axis0 %.6f %.6f %.6f ",
               sqlite3_column_int64(statement, 0), kind, sqlite3_column_double(statement, 2), sqlite3_column_double(statement, 3),
               sqlite3_column_double(statement, 4), sqlite3_column_double(statement, 5),
               sqlite3_column_double(statement, 6), sqlite3_column_double(statement, 7),
               le_float64(axes), le_float64(axes + 8 * 3), le_float64(axes + 8 * 6));
        int normal_nulls = (sqlite3_column_type(statement, 9) == SQLITE_NULL)
                           + (sqlite3_column_type(statement, 10) == SQLITE_NULL)
                           + (sqlite3_column_type(statement, 11) == SQLITE_NULL);
        if (normal_nulls != 0 && normal_nulls != 3)
            fail(1, "not a valid landmark map", "landmarks.normal_x/y/z are partly NULL");
        if (normal_nulls == 3)
            printf("normal none ");
        else
            printf("normal %.6f %.6f %.6f ", sqlite3_column_double(statement, 9),
                   sqlite3_column_double(statement, 10), sqlite3_column_double(statement, 11));
        printf("size %.6f num_views %lld views %lld points %lld patches %lld colour %s\n",
               sqlite3_column_double(statement, 12), sqlite3_column_int64(statement, 13),
               sqlite3_column_int64(statement, 15), sqlite3_column_int64(statement, 16),
               sqlite3_column_int64(statement, 17), colour);
    }
    sqlite3_finalize(statement);
}

static void print_edges(void)
{
    sqlite3_stmt *statement = prepare(
        "SELECT kind, landmark_a, landmark_b, weight, distance, offset_a_x, offset_a_y, offset_a_z "
        "FROM landmark_edges ORDER BY edge_id");
    while (step(statement)) {
        const char *kind = text(statement, 0, "landmark_edges.kind");
        require(statement, 1, 7, "landmark_edges");
        printf("edge %s %lld %lld weight %.6f distance %.6f offset_a %.6f %.6f %.6f\n", kind,
               sqlite3_column_int64(statement, 1),
               sqlite3_column_int64(statement, 2), sqlite3_column_double(statement, 3),
               sqlite3_column_double(statement, 4), sqlite3_column_double(statement, 5),
               sqlite3_column_double(statement, 6), sqlite3_column_double(statement, 7));
    }
    sqlite3_finalize(statement);
}

int main(int argc, char **argv)
{
    if (argc != 2) {
        fprintf(stderr, "usage: %s MAP.lmap\n", argv[0]);
        return 2;
    }
    check_file(argv[1]);
    if (sqlite3_open_v2(argv[1], &db, SQLITE_OPEN_READONLY, NULL) != SQLITE_OK)
        fail(1, "cannot open", db ? sqlite3_errmsg(db) : argv[1]);
    sqlite3_stmt *check = prepare("PRAGMA quick_check");
    if (!step(check) || sqlite3_column_text(check, 0) == NULL
        || strcmp((const char *)sqlite3_column_text(check, 0), "ok") != 0) {
        char detail[200];
        const char *first = (const char *)sqlite3_column_text(check, 0);
        snprintf(detail, sizeof detail, "%s", first ? first : "no answer");
        for (char *c = detail; *c; ++c) /* SQLite's report spans lines; the refusal is one */
            if (*c == '\n' || *c == '\r')
                *c = ' ';
        sqlite3_finalize(check);
        fail(1, "damaged map file (SQLite's quick_check)", detail);
    }
    sqlite3_finalize(check);
    print_meta();
    print_keyframes();
    print_landmarks();
    print_edges();
    sqlite3_close(db);
    return 0;
}
