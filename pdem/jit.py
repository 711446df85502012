"""One set of numba flags for every kernel of the project."""
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

# cache: compile once per machine; error_model numpy: no zero-division branches in hot loops.
# fastmath without reassociation: x/L becomes x*(1/L) hoisted out of loops (arcp) and
# multiply-adds fuse (contract); sums keep their order, so results stay reproducible.
JIT = dict(cache=True, nogil=True, error_model="numpy",
           fastmath={"nnan", "ninf", "nsz", "arcp", "contract"})


def kernel(fn):
    return njit(**JIT)(fn)


def inline(fn):
    """Small scalar laws, inlined into the loops that call them."""
    return njit(inline="always", **JIT)(fn)


# Two machine instructions numba does not expose, as LLVM intrinsics inlined into the
# kernels that call them: a population count (one instruction on x86-64 and ARM, where
# the bit-twiddling version took a dozen) and a prefetch (a hint: it cannot fault or
# change a result, and it starts a read that would otherwise miss when it is needed).

@intrinsic
def popcount(typingctx, word):
    """Number of set bits of a uint64."""
    if word != types.uint64:
        return None

    def codegen(context, builder, signature, args):
        return builder.zext(builder.ctpop(args[0]), ir.IntType(64))
    return types.int64(types.uint64), codegen


def _prefetch_codegen(context, builder, signature, args):
    """llvm.prefetch (read, keep in all levels, data) of the element the index
    arguments name, the array's remaining axes at 0."""
    array_type = signature.args[0]
    view = context.make_array(array_type)(context, builder, args[0])
    index = [context.cast(builder, value, kind, types.intp) for value, kind in zip(args[1:], signature.args[1:])]
    index += [context.get_constant(types.intp, 0)] * (array_type.ndim - len(index))
    pointer = cgutils.get_item_pointer(context, builder, array_type, view, index, wraparound=False)
    byte_pointer = ir.PointerType(ir.IntType(8))
    function = cgutils.get_or_insert_function(
        builder.module, ir.FunctionType(ir.VoidType(), [byte_pointer] + [ir.IntType(32)] * 3), "llvm.prefetch")
    read, keep, data = (ir.Constant(ir.IntType(32), v) for v in (0, 3, 1))
    builder.call(function, [builder.bitcast(pointer, byte_pointer), read, keep, data])
    return context.get_dummy_value()


@intrinsic
def prefetch(typingctx, array, i, j):
    """Start reading the cache line of array[i, j, 0] (a 3-D C-contiguous array)."""
    if not (isinstance(array, types.Array) and array.ndim == 3 and isinstance(i, types.Integer)
            and isinstance(j, types.Integer)):
        return None
    return types.void(array, i, j), _prefetch_codegen


@intrinsic
def prefetch_item(typingctx, array, i):
    """Start reading the cache line of array[i] (of its row i, at its start)."""
    if not (isinstance(array, types.Array) and isinstance(i, types.Integer)):
        return None
    return types.void(array, i), _prefetch_codegen
