/* A QEMU TCG plugin (plugin API version 1, as in QEMU 7.2): executed guest instructions per
 * translation block, printed at exit as "ADDRESS COUNT" lines (hex start address of the block,
 * instructions executed in it) on the plugin log. `by_function.py ELF LOG [N]` sums them per
 * function symbol: where a firmware's instructions go, exactly (the same counting as
 * ../shared/tools/qemu-insn, whose total equals the sum of these lines).
 * Build:  cc -O2 -shared -fPIC -o libprof.so prof.c
 * Use:    qemu-system-arm -machine mps2-an500 -cpu cortex-m7 ... -kernel ELF \
 *             -plugin ./libprof.so -d plugin -D prof.log
 *         python3 by_function.py ELF prof.log 20 */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <stddef.h>
typedef uint64_t qemu_plugin_id_t;
struct qemu_plugin_tb;
typedef struct qemu_info_t qemu_info_t;
enum qemu_plugin_op { QEMU_PLUGIN_INLINE_ADD_U64 };
typedef void (*tb_trans_cb)(qemu_plugin_id_t id, struct qemu_plugin_tb *tb);
typedef void (*udata_cb)(qemu_plugin_id_t id, void *userdata);
void qemu_plugin_register_vcpu_tb_trans_cb(qemu_plugin_id_t id, tb_trans_cb cb);
size_t qemu_plugin_tb_n_insns(const struct qemu_plugin_tb *tb);
uint64_t qemu_plugin_tb_vaddr(const struct qemu_plugin_tb *tb);
void qemu_plugin_register_vcpu_tb_exec_inline(struct qemu_plugin_tb *tb, enum qemu_plugin_op op, void *ptr, uint64_t imm);
void qemu_plugin_register_atexit_cb(qemu_plugin_id_t id, udata_cb cb, void *userdata);
void qemu_plugin_outs(const char *string);
__attribute__((visibility("default"))) int qemu_plugin_version = 1;
struct ent { uint64_t vaddr, n, count; struct ent *next; };
static struct ent *head;
static void on_translate(qemu_plugin_id_t id, struct qemu_plugin_tb *tb) {
    struct ent *e = calloc(1, sizeof *e);
    e->vaddr = qemu_plugin_tb_vaddr(tb); e->n = qemu_plugin_tb_n_insns(tb); e->next = head; head = e;
    qemu_plugin_register_vcpu_tb_exec_inline(tb, QEMU_PLUGIN_INLINE_ADD_U64, &e->count, e->n);
}
static void prof_exit(qemu_plugin_id_t id, void *p) {
    char line[96];
    for (struct ent *e = head; e; e = e->next) if (e->count) {
        snprintf(line, sizeof line, "%llx %llu\n", (unsigned long long)e->vaddr, (unsigned long long)e->count);
        qemu_plugin_outs(line);
    }
}
__attribute__((visibility("default"))) int qemu_plugin_install(qemu_plugin_id_t id, const qemu_info_t *info, int argc, char **argv) {
    qemu_plugin_register_vcpu_tb_trans_cb(id, on_translate);
    qemu_plugin_register_atexit_cb(id, prof_exit, NULL);
    return 0;
}
